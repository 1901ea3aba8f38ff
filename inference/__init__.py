"""Using a trained model: zero-shot text queries (liftgs-query)."""
