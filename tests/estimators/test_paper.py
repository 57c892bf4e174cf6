"""The paper's graph method, kept as the baseline that `bench graph --baseline paper` measures
o3dtrack's fit against."""

import numpy as np

from o3dtrack.estimators.paper import PaperGraphFitter, angles_from_nodes, paper_run
from o3dtrack.io.recording import Recording
from o3dtrack.sim.simulate import default_rig, make_trajectory, simulate
from o3dtrack.vision.cloud import arm_cloud


def test_angles_read_off_the_nodes_are_the_kinematics_inverse(arm, rng):
    states = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (200, 3))
    for angles in states[arm.within_limits(states)][:30]:
        np.testing.assert_allclose(angles_from_nodes(arm.nodes_from_angles(angles)), angles,
                                   atol=1e-9)


def test_the_papers_fit_follows_the_arm_frame_to_frame(tmp_path, arm):
    """Consecutive frames of the squares at 10 FPS, true masks and pose: warm-started from frame
    to frame, the free graph follows the arm (a graph folded onto itself is tens of degrees
    off)."""
    simulate(tmp_path, make_trajectory("squares", arm), frames=25, fps=10.0,
             cameras=default_rig()[:1], seed=7)
    rec = Recording(tmp_path / "left")
    truth = np.radians(rec.state_at()[0])
    clouds = [arm_cloud(f, f.mask == 255, rec.cam2robot) for f in rec]
    angles, seconds = paper_run(PaperGraphFitter(arm), clouds)
    errors = np.degrees(np.abs(angles - truth))
    assert np.isfinite(errors).all()
    # about 4 deg at the median and 11 at worst, raw: the free nodes sit on the seen surface,
    # off the joint axes, the bias the correction learns
    assert np.median(errors) < 6.0
    assert errors.max() < 20.0
    assert (seconds > 0).all()
