"""`bench generalise`: the pairs of arm and rig it runs the chain on, and its table (the chain
itself, on runs far too short for accuracy, runs in tests/cli)."""

from o3dtrack.experiments.generalise import HEADER, TUNING, PairResult, summary_rows, urdf_pairs


def test_bench_generalise_puts_a_urdf_arm_on_each_rig_and_reports_its_meshes():
    """`bench generalise --arm robot.urdf`: each pair's rig once, with the URDF's own arm, and the
    fit on its meshes in a column of its own (the chain itself runs in tests/cli)."""
    pairs = urdf_pairs(TUNING)
    assert all(variant == "default" for variant, *_ in pairs)
    assert [p[2:] for p in pairs] == list(dict.fromkeys(p[2:] for p in TUNING))
    result = PairResult(pairs[0], calibration={"left": {"rotation_deg": 0.1, "workspace_mm": 1.0}})
    result.tracking = {("graph", "left"): {"err_alpha_deg": 0.3, "err_pos_mm": 1.7},
                       ("mesh", "left"): {"err_alpha_deg": 0.16, "err_pos_mm": 0.8}}
    rows = summary_rows([result])
    assert rows[0][HEADER.index("graph on meshes")] == "0.16 / 0.8"
    assert any(r[0] == "mesh: mean over 1 pairs" for r in rows)
