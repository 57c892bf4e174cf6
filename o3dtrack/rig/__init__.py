"""A rig of cameras and a robot, live: recording runs with the uArm, and the virtual rig that
the monitor watches without hardware."""
