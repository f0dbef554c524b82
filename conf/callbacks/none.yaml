# No callbacks at all (no checkpoints, no metrics).
