"""Metrics and the liftgs-eval command (ScanNet instance AP, referential grounding Acc@k)."""
