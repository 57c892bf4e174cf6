"""Tracking: a fitted model bound to calibrated cameras, the model directories, the training
data and the models of several cameras fused, the tracking loop that writes the output CSV, the
safety monitor, and the chain of steps a user runs (train, then track)."""
