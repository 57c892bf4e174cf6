"""Tracking: a fitted model bound to calibrated cameras, the model directories, the tracking
loop that writes the output CSV, fused cameras, and the safety monitor."""
