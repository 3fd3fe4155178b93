"""Lazy, per-tensor access to checkpoints in the layouts people have."""
