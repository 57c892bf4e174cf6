"""Arms read from a URDF with meshes: the tests export our simulated arms, read them back, and
check the kinematics, the limits and the surfaces against the arm they came from."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from o3dtrack.arm.loader import load_arm
from o3dtrack.errors import ConfigError
from o3dtrack.io.recording import Recording
from o3dtrack.sim.scene import ArmSurface
from o3dtrack.sim.simulate import simulate_run
from o3dtrack.sim.variants import detailed_parts

from conftest import run_cli

pytest.importorskip("yourdfpy")

DIMENSIONS = ("lower_arm", "forearm", "shoulder_height", "shoulder_offset", "effector_forward",
              "effector_down")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, arm):
    """The detailed uArm written as a URDF by ``o3dtrack export-urdf``."""
    path = tmp_path_factory.mktemp("urdf") / "detailed.urdf"
    run_cli("export-urdf", "-o", path, "--arm-variant", "detailed")
    return path


def posed_vertices(surface, angles):
    return np.sort(surface.moving(angles).vertices, axis=0)


def test_an_exported_urdf_reads_back_as_the_arm_it_came_from(exported, arm, rng):
    loaded = load_arm(exported)
    for name in DIMENSIONS:
        assert getattr(loaded, name) == pytest.approx(getattr(arm, name), abs=1e-9)
    np.testing.assert_allclose(loaded.limits, arm.limits, atol=1e-9)
    np.testing.assert_allclose(loaded.elbow_limits, arm.elbow_limits, atol=1e-9)
    np.testing.assert_allclose(loaded.reference_poses, arm.reference_poses, atol=1e-9)
    # the base's size and the tubes' radii come from the meshes: the base cylinder exactly,
    # each tube within the link's half width and thickness of the simulator's detailed arm
    assert loaded.base_radius == pytest.approx(arm.base_radius, abs=1e-6)
    assert loaded.base_height == pytest.approx(arm.base_height, abs=1e-6)
    assert np.all((loaded.link_radii > 0.01) & (loaded.link_radii < 0.05))
    code, _, err = run_cli("export-urdf", "-o", exported, check=False)
    assert code == 1 and "--overwrite" in err
    truth = ArmSurface(arm, detailed_parts(arm))
    read = ArmSurface(loaded)
    for angles in rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (5, 3)):
        np.testing.assert_allclose(loaded.key_points(angles), arm.key_points(angles), atol=1e-9)
        # STL stores float32: 0.1 um at these sizes
        np.testing.assert_allclose(posed_vertices(read, angles), posed_vertices(truth, angles),
                                   atol=1e-6)


def _relative_chain(exported, path):
    """The same arm in another URDF's habits: the base joint's zero at B = 0 (a turned origin),
    the elbow joint relative to the lower arm, the end effector levelled by two mimic joints in a
    row, the tool named tcp, the joints named otherwise and the base drawn as a primitive."""
    tree = ET.parse(exported)
    robot = tree.getroot()
    for joint in robot.findall("joint"):
        robot.remove(joint)
    for link in robot.findall("link"):
        if link.get("name") == "elbow":
            robot.remove(link)
        if link.get("name") == "base":
            for visual in link.findall("visual"):
                link.remove(visual)
            visual = ET.SubElement(link, "visual")
            ET.SubElement(visual, "origin", xyz="0 0 0.0375", rpy="0 0 0")
            ET.SubElement(ET.SubElement(visual, "geometry"), "cylinder", radius="0.07",
                          length="0.075")
        if link.get("name") == "tool":
            link.set("name", "tcp")
    ET.SubElement(robot, "link", name="wrist_mid")
    robot.remove(robot.find("o3dtrack"))

    def joint(name, parent, child, xyz, rpy="0 0 0", axis=None, limit=None, mimic=None, mul=None):
        element = ET.SubElement(robot, "joint", name=name,
                                type="fixed" if axis is None else "revolute")
        ET.SubElement(element, "parent", link=parent)
        ET.SubElement(element, "child", link=child)
        ET.SubElement(element, "origin", xyz=xyz, rpy=rpy)
        if axis is not None:
            ET.SubElement(element, "axis", xyz=axis)
            ET.SubElement(element, "limit", lower=str(limit[0]), upper=str(limit[1]), effort="1",
                          velocity="1")
        if mimic is not None:
            ET.SubElement(element, "mimic", joint=mimic, multiplier=str(mul), offset="0")

    deg = np.radians
    joint("yaw", "base", "turret", "0 0 0", rpy=f"0 0 {-np.pi / 2!r}", axis="0 0 1",
          limit=deg([0.0, 180.0]))
    joint("shoulder", "turret", "lower", "0.0132 0 0.1074", axis="0 -1 0", limit=deg([-4, 135.6]))
    # q = L + R about +y: the forearm pitched down from the lower arm; its range is the elbow's
    joint("elbow", "lower", "fore", "0.14207 0 0", axis="0 1 0", limit=deg([29.0, 170.0]))
    joint("w1", "fore", "wrist_mid", "0.15881 0 0", axis="0 1 0", limit=[-3.0, 0.0],
          mimic="elbow", mul=-1)
    joint("w2", "wrist_mid", "effector", "0 0 0", axis="0 1 0", limit=[-0.1, 2.4],
          mimic="shoulder", mul=1)
    joint("tcp", "effector", "tcp", "0.05665 0 -0.07455")
    tree.write(path)
    return path


def test_a_urdf_in_other_conventions_reads_as_the_same_arm(exported, arm, rng):
    loaded = load_arm(_relative_chain(exported, exported.parent / "relative.urdf"))
    for name in DIMENSIONS:
        assert getattr(loaded, name) == pytest.approx(getattr(arm, name), abs=1e-9)
    # B and L are limited by their joints, the elbow by the relative joint's range, and R only
    # by what those two leave it
    np.testing.assert_allclose(np.degrees(loaded.limits[:2]), [[0.0, 180.0], [-4.0, 135.6]],
                               atol=1e-6)
    np.testing.assert_allclose(np.degrees(loaded.elbow_limits), [10.0, 151.0], atol=1e-6)
    np.testing.assert_allclose(np.degrees(loaded.limits[2]), [29.0 - 135.6, 170.0 + 4.0], atol=1e-6)
    # without an <o3dtrack> element the calibration poses are derived, and lie within the limits
    assert len(loaded.reference_poses) == 3 and loaded.within_limits(loaded.reference_poses).all()
    truth = ArmSurface(load_arm(exported))
    read = ArmSurface(loaded)
    for angles in rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (5, 3)):
        np.testing.assert_allclose(posed_vertices(read, angles), posed_vertices(truth, angles),
                                   atol=1e-6)
    # the primitive base: a cylinder of 70 mm radius, 75 mm high
    assert loaded.base_radius == pytest.approx(0.07, abs=1e-6)
    assert loaded.base_height == pytest.approx(0.075, abs=1e-6)


def test_simulating_a_urdf_arm_draws_its_meshes(exported, arm, tmp_path):
    common = dict(frames=2, noise="none", cameras=("left",), clutter=0)
    simulate_run(tmp_path / "urdf", "hold", load_arm(exported), **common)
    simulate_run(tmp_path / "toml", "hold", arm, arm_variant="detailed", **common)
    a, b = Recording(tmp_path / "urdf" / "left"), Recording(tmp_path / "toml" / "left")
    for i in range(2):
        assert (a.frame(i).mask == 255).sum() > 1000
        np.testing.assert_array_equal(a.frame(i).depth, b.frame(i).depth)
    with pytest.raises(ConfigError, match="own meshes"):
        simulate_run(tmp_path / "v", "hold", load_arm(exported), arm_variant="random",
                     **common)


@pytest.mark.parametrize("edit, message", [
    # the effector fixed to the forearm: nothing below it stays level
    (lambda r: _joint(r, "wrist_level").set("type", "fixed"), "stays level"),
    # a fourth actuated joint
    (lambda r: _joint(r, "wrist_level").remove(_joint(r, "wrist_level").find("mimic")),
     "4 actuated joints"),
    # the base turning about a tilted axis: the shoulder's height changes with B
    (lambda r: _joint(r, "B").find("axis").set("xyz", "0.2 0 1"), "does not move like a uArm"),
    # a calibration pose the joints cannot reach
    (lambda r: r.find("o3dtrack").set("reference_poses_deg", "90 150 30"),
     "outside its range"),
    # a mesh file that is not there
    (lambda r: r.find("link/visual/geometry/mesh").set("filename", "meshes/none.stl"),
     "cannot read mesh"),
])
def test_a_urdf_unlike_a_uarm_is_refused_in_one_line(exported, tmp_path, edit, message):
    tree = ET.parse(exported)
    edit(tree.getroot())
    path = exported.parent / f"bad-{message.split()[0]}.urdf"
    tree.write(path)
    with pytest.raises(ConfigError, match=message):
        load_arm(path)
    code, _, err = run_cli("simulate", "-o", tmp_path / "out", "--arm", path, check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1 and message in err


def _joint(robot, name):
    return next(j for j in robot.findall("joint") if j.get("name") == name)
