"""Training samples from the shard store (DESIGN section 10)."""
