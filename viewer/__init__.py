"""liftgs-view: the store's frames, segments, fused chunks and a model's answers in a browser (viser)."""
