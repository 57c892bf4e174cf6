"""The simulator: a scene like the paper's seen by two D435-like depth cameras."""
