"""Training samples from the shard store (docs/DESIGN.md, "Training")."""
