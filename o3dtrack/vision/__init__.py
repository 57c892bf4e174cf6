"""From depth to the arm in the robot frame: the background mask, depth to cloud, calibration
of a camera into the robot frame and its refinement over a training run, the calibrated camera
that turns a frame into its arm cloud, several cameras' clouds fused, and two cameras' clouds
held against each other."""
