"""The simulator: a scene like the paper's seen by D435-like depth cameras, the arm's motions,
arm variants and random rigs, and the virtual uArm with cameras drawing it in real time."""
