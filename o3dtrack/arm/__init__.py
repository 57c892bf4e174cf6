"""The arm: its kinematics and joint limits, arms read from a URDF, the learned surface, and
the compiled inner loops that score a cloud against the posed arm."""
