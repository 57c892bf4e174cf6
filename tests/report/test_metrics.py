import numpy as np

from o3dtrack.io.output import TrackWriter, read_track
from o3dtrack.io.result import TrackResult
from o3dtrack.report.metrics import tracking_errors


def test_errors_against_known_offsets(arm, rng, tmp_path):
    truth = rng.uniform([40, 30, 10], [140, 90, 50], (50, 3))
    estimate = truth + [1.0, -2.0, 0.5]
    with TrackWriter(tmp_path / "t.csv") as w:
        for i, a in enumerate(estimate):
            angles = np.radians(a)
            result = TrackResult("ok", angles, arm.tool_from_angles(angles), 0.003) if i % 10 \
                else TrackResult("no_arm")
            w.write(i, i / 6, result)
    _, stamps, angles, tool, ok = read_track(tmp_path / "t.csv")
    np.testing.assert_allclose(stamps, np.arange(50) / 6, atol=1e-6)
    truth_tool = arm.tool_from_angles(np.radians(truth)) * 1000
    m = tracking_errors(angles, truth, tool, truth_tool, ok)
    assert m["misses"] == 5 and m["frames"] == 50
    np.testing.assert_allclose([m["mae_alpha0_deg"], m["mae_alpha1_deg"], m["mae_alpha2_deg"]],
                               [1.0, 2.0, 0.5], atol=1e-3)
    assert abs(m["err_alpha_deg"] - 3.5 / 3) < 1e-3
    expected = np.linalg.norm(arm.tool_from_angles(np.radians(estimate[ok])) * 1000 - truth_tool[ok],
                              axis=1).mean()
    assert abs(m["err_pos_mm"] - expected) < 0.01
