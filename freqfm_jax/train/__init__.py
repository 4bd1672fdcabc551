"""Training: train state, optimizer, sharding, checkpoints, the loop and its logging."""
