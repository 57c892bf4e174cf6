import numpy as np
import pytest

from o3dtrack.arm.loader import default_arm_path, load_arm
from o3dtrack.arm.model import EDGES
from o3dtrack.errors import ConfigError, JointLimitError


def random_states(arm, rng, n):
    """Uniform states within the joint limits (coupled limit included)."""
    low, high = arm.limits[:, 0], arm.limits[:, 1]
    states = rng.uniform(low, high, size=(4 * n, 3))
    return states[arm.within_limits(states)][:n]


def test_the_tool_at_the_check_pose_is_where_the_firmware_puts_it(arm):
    tool = arm.tool_from_angles(np.radians([90.0, 90.0, 0.0]))
    np.testing.assert_allclose(tool * 1000, [228.66, 0.0, 174.92], atol=1e-9)


def test_dimensions_come_from_the_data_file(arm):
    assert arm.lower_arm == pytest.approx(0.14207)
    assert arm.forearm == pytest.approx(0.15881)
    np.testing.assert_allclose(np.degrees(arm.limits[1]), [-4.0, 135.6])


def test_firmware_formula_on_random_states(arm, rng):
    """The vendor firmware's angle_to_coord plus the end-effector offset, on 1000 states."""
    states = random_states(arm, rng, 1000)
    b, l, r = states.T
    stretch = np.cos(l) * 142.07 + np.cos(r) * 158.81 + 13.2 + 56.65
    theta = b - np.pi / 2  # the firmware's base angle is B - 90
    expected = np.stack([stretch * np.cos(theta), stretch * np.sin(theta),
                         np.sin(l) * 142.07 - np.sin(r) * 158.81 + 107.4 - 74.55], axis=1)
    np.testing.assert_allclose(arm.tool_from_angles(states) * 1000, expected, atol=1e-9)


def test_vectorised_over_leading_axes(arm, rng):
    states = random_states(arm, rng, 24).reshape(2, 12, 3)
    nodes = arm.nodes_from_angles(states)
    assert nodes.shape == (2, 12, 5, 3)
    np.testing.assert_allclose(nodes[1, 5], arm.nodes_from_angles(states[1, 5]))


def test_link_lengths_along_edges(arm, rng):
    nodes = arm.nodes_from_angles(random_states(arm, rng, 50))
    lengths = np.linalg.norm(nodes[:, EDGES[:, 1]] - nodes[:, EDGES[:, 0]], axis=-1)
    expected = [np.hypot(arm.shoulder_offset, arm.shoulder_height), arm.lower_arm, arm.forearm,
                np.hypot(arm.effector_forward, arm.effector_down)]
    np.testing.assert_allclose(lengths, np.broadcast_to(expected, lengths.shape), atol=1e-12)


def test_inverse_kinematics_round_trip(arm, rng):
    states = random_states(arm, rng, 500)
    # elbow-up solutions only: the lower arm above the line from shoulder to wrist
    nodes = arm.nodes_from_angles(states)
    np.testing.assert_allclose(arm.tool_from_angles(arm.angles_from_tool(nodes[:, 4])), nodes[:, 4],
                               atol=1e-9)


def test_inverse_kinematics_out_of_reach(arm):
    with pytest.raises(JointLimitError, match="reach"):
        arm.angles_from_tool([1.0, 0.0, 0.1])


@pytest.mark.parametrize("state, message", [
    ((90, 140, 10), r"alpha1 = 140\.00 deg is outside its range \[-4\.00, 135\.60\]"),
    ((-5, 60, 30), r"alpha0 = -5\.00 deg is outside its range \[0\.00, 180\.00\]"),
    ((90, 60, 125), r"alpha2 = 125\.00 deg"),
    ((90, 100, 75), r"180 - alpha1 - alpha2 = 5\.00 deg is outside its range \[10\.00, 151\.00\]"),
])
def test_limits_name_the_angle_and_range(arm, state, message):
    with pytest.raises(JointLimitError, match=message):
        arm.check_angles(np.radians(state))
    assert not arm.within_limits(np.radians(state))


def test_limits_accept_states_inside(arm, rng):
    states = random_states(arm, rng, 100)
    assert arm.check_angles(states) is not None
    assert arm.within_limits(states).all()


def test_shape_guard(arm):
    with pytest.raises(ValueError, match=r"Expected angles of shape \(\.\.\., 3\), got \(2,\)"):
        arm.nodes_from_angles([1.0, 2.0])


def test_bad_arm_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_arm(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[dimensions_mm]\nlower_arm = 1\n")
    with pytest.raises(ConfigError, match="forearm"):
        load_arm(bad)


def test_base_is_optional(arm, tmp_path):
    from o3dtrack.vision.background import ArmZone

    assert arm.base_radius == pytest.approx(0.070) and arm.base_height == pytest.approx(0.075)
    text = default_arm_path().read_text()
    start = text.index("[base_mm]")
    plain = tmp_path / "no_base.toml"
    plain.write_text(text[:start] + text[text.index("[surface_mm]"):])
    other = load_arm(plain)
    assert other.base_radius is None and ArmZone.for_arm(other, np.eye(4)) is None
    assert not other.in_base_zone(np.zeros((3, 3))).any()


def test_base_zone_is_above_the_base_below_the_shoulder_block(arm):
    radius, bottom, top = arm.base_zone()
    assert radius == arm.base_radius and bottom > arm.base_height and top > arm.shoulder_height
    p1 = arm.nodes_from_angles(np.radians([70.0, 60.0, 30.0]))[1]
    points = np.array([p1,                                         # the shoulder: inside
                       [0.0, 0.0, arm.base_height],                # the base's top face: out
                       [0.0, 0.0, arm.base_height - 0.02],         # inside the base: out
                       [0.9 * radius, 0.0, p1[2]],                 # the block's far corner: in
                       [1.1 * radius, 0.0, p1[2]],                 # beside it: out
                       [0.0, 0.0, top + 0.01]])                    # above the block: out
    np.testing.assert_array_equal(arm.in_base_zone(points), [True, False, False, True, False, False])
