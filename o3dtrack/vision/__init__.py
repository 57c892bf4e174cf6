"""From depth to the arm in the robot frame: the background mask, depth to cloud, calibration
of a camera into the robot frame and its refinement over a training run."""
