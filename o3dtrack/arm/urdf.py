"""Arms described by a URDF whose links carry meshes: read their kinematics, limits and surfaces,
and write one for the simulator's arm.

The tracker's kinematics (``o3dtrack.arm.model``) are those of the uArm Swift Pro's structure: a base
rotation B, a lower arm at elevation L and a forearm at R below horizontal, turned by parallelograms
that keep the end effector level. A URDF of such an arm is read without assuming how it names or
signs its joints:

- its three actuated joints, in chain order, turn the block on the base (about the vertical axis
  through the root link's origin), the lower arm about the shoulder and the forearm about the
  elbow; each joint's origin is where its pin line crosses the arm's plane;
- below the forearm a link stays level at every pose (it hangs on a mimic joint, or on several):
  the end effector; its joint's origin is the wrist;
- the tool point P4 is the origin of a link fixed to the end effector, named ``tool``, ``tcp``,
  ``tool0`` or ``tip``, or else the effector's one leaf link.

The link lengths and offsets are measured from the joint origins at a few configurations, the
angles (B, L, R) of a configuration from where its joints are, and the joint limits become limits on
(B, L, R) and on the elbow 180 - L - R through the (linear) map between the two. The tube radii the
first calibration fits with are measured from the meshes. A URDF cannot hold a limit that couples two
joints, or poses to hold for calibration; an optional element ``<o3dtrack
elbow_limits_deg="10 151" reference_poses_deg="45 60 30, 90 60 30"/>`` in ``<robot>`` does
(``write_urdf`` writes it), and without it they are derived from the joint limits.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from o3dtrack.arm.model import LINKS, ArmModel, distance_to_segments
from o3dtrack.errors import ConfigError, JointLimitError

#: Names a tool frame goes by in URDFs.
TOOL_NAMES = ("tool", "tcp", "tool0", "tip")
#: Part names of the meshes an ``ArmModel`` carries: the static base and ``o3dtrack.arm.model.LINKS``.
BASE = "base"
#: Agreement asked of lengths and poses measured at several configurations (metres, radians).
_TOL = 1e-5


def _import_yourdfpy(path):
    try:
        import trimesh
        import yourdfpy
    except ImportError as exc:
        raise ConfigError(f"{path}: reading a URDF needs yourdfpy and trimesh ({exc.name} is "
                          "missing): pip install 'o3dtrack[urdf]'") from None
    return yourdfpy, trimesh


# ---------------------------------------------------------------------------------- reading
def load_urdf(path):
    """Read an arm of the uArm's structure from a URDF (module docstring).

    Returns
    -------
    o3dtrack.arm.model.ArmModel
        With ``meshes``: the base's and each link's surface in that link's frame.

    Raises
    ------
    ConfigError
        If the file cannot be read, or the arm it describes does not move like a uArm.
    """

    path = Path(path)
    yourdfpy, trimesh = _import_yourdfpy(path)
    try:
        robot = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    except Exception as exc:  # yourdfpy lets lxml's, its own and OS errors through, unwrapped
        raise ConfigError(f"{path}: cannot read URDF: {exc}") from None
    chain = _Chain(robot, path)
    dims, angles_of = chain.kinematics()
    limits, elbow = chain.limits(angles_of)
    extra = _extension(path)
    if "elbow_limits_deg" in extra:
        elbow = np.radians(_numbers(extra["elbow_limits_deg"], path, "elbow_limits_deg", 2))
    meshes = chain.meshes(trimesh)
    for name in (BASE, *LINKS):
        if name not in meshes:
            raise ConfigError(f"{path}: no visual geometry on the {name} (links "
                              f"{', '.join(chain.parts[name]) or 'none'}); o3dtrack needs every "
                              "part's surface")
    base = meshes[BASE][0]
    partial = ArmModel(**dims, limits=limits, elbow_limits=elbow, link_radii=np.zeros(4),
                       reference_poses=np.zeros((0, 3)), name=robot.robot.name)
    if "reference_poses_deg" in extra:
        rows = [r for r in extra["reference_poses_deg"].split(",") if r.strip()]
        poses = np.radians([_numbers(r, path, "reference_poses_deg", 3) for r in rows])
        try:
            partial.check_angles(poses)
        except JointLimitError as exc:
            raise ConfigError(f"{path}: <o3dtrack reference_poses_deg>: {exc}") from None
    else:
        poses = default_reference_poses(partial)
    return dataclasses.replace(partial, link_radii=link_radii_from_meshes(partial, meshes),
                               reference_poses=poses,
                               base_radius=float(np.hypot(base[:, 0], base[:, 1]).max()),
                               base_height=float(base[:, 2].max()), meshes=meshes)


class _Chain:
    """The URDF's links grouped into the arm's parts (``parts``: part -> link names, and
    ``link_in_part``: link -> (part, link -> part frame transform)), by how they move."""

    def __init__(self, robot, path):
        self.robot, self.path = robot, path
        joints = robot.robot.joints
        self.child_joint = {j.child: j for j in joints}
        self.children = {}
        for j in joints:
            self.children.setdefault(j.parent, []).append(j.child)
        names = list(robot.actuated_joint_names)
        if len(names) != 3:
            raise ConfigError(f"{path}: {len(names)} actuated joints ({', '.join(names) or 'none'}); "
                              "o3dtrack's arms have three (base, shoulder, elbow) along one chain")
        depth = {n: len(self._ancestors(robot.joint_map[n].child)) for n in names}
        self.actuated = sorted(names, key=depth.get)
        self.index = [names.index(n) for n in self.actuated]  # chain order -> cfg order
        for a, b in zip(self.actuated, self.actuated[1:]):
            if robot.joint_map[a].child not in self._ancestors(robot.joint_map[b].child):
                raise ConfigError(f"{path}: joints {a} and {b} are not on one chain")
        self.lo, self.hi = [], []
        for n in self.actuated:
            limit = robot.joint_map[n].limit
            bounded = (robot.joint_map[n].type == "revolute" and limit is not None
                       and limit.lower is not None and limit.upper is not None)
            self.lo.append(limit.lower if bounded else -np.inf)
            self.hi.append(limit.upper if bounded else np.inf)
        self.lo, self.hi = np.asarray(self.lo, float), np.asarray(self.hi, float)

    def _ancestors(self, link):
        """The link and every link above it."""
        out = [link]
        while out[-1] in self.child_joint:
            out.append(self.child_joint[out[-1]].parent)
        return out

    def _below(self, link):
        out, todo = [], [link]
        while todo:
            out.append(todo.pop())
            todo.extend(self.children.get(out[-1], []))
        return out

    def configurations(self, count=6):
        """Joint values (count, 3), chain order: the middle of each range and seeded spreads."""
        lo = np.where(np.isfinite(self.lo), self.lo, -np.pi / 2)
        hi = np.where(np.isfinite(self.hi), self.hi, np.pi / 2)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        rng = np.random.default_rng(0)
        return mid + half * np.vstack([np.zeros(3), rng.uniform(-0.6, 0.6, (count - 1, 3))])

    def poses(self, q):
        """Every link's pose (link -> root) at chain-order joint values ``q`` (3,)."""
        cfg = np.zeros(3)
        cfg[self.index] = q
        self.robot.update_cfg(cfg)
        root = self.robot.base_link
        return {link.name: self.robot.get_transform(link.name, root)
                for link in self.robot.robot.links}

    def kinematics(self):
        """The arm's dimensions, and functions giving the link frames and the angles (B, L, R)
        of chain-order joint values; the links sorted into the parts (``self.parts``)."""

        path, qs = self.path, self.configurations()
        turret, lower, fore = (self.robot.joint_map[n].child for n in self.actuated)
        poses = [self.poses(q) for q in qs]
        # the end effector: the first link below the forearm that stays level (turns with B only)
        effector = None
        for link in sorted(self._below(fore), key=lambda n: len(self._ancestors(n))):
            rel = [p[turret][:3, :3].T @ p[link][:3, :3] for p in poses]
            if link != fore and all(np.allclose(r, rel[0], atol=_TOL) for r in rel):
                effector = link
                break
        if effector is None:
            raise ConfigError(f"{path}: no link below {fore} stays level at every pose; o3dtrack's "
                              "arms keep the end effector level (the uArm's parallelograms)")
        tool = self._tool(effector, poses)

        def points(p):
            return np.array([p[n][:3, 3] for n in (lower, fore, effector, tool)])

        def angles_and_dims(p):
            shoulder, elbow, wrist, tip = points(p)
            horizontal = np.array([shoulder, elbow, wrist, tip])[:, :2]
            far = horizontal[np.argmax(np.linalg.norm(horizontal, axis=1))]
            u = np.array([*far / np.linalg.norm(far), 0.0])
            a, b, c = elbow - shoulder, wrist - elbow, tip - wrist
            angles = np.array([np.arctan2(u[1], u[0]) + np.pi / 2,
                               np.arctan2(a[2], a @ u), np.arctan2(-b[2], b @ u)])
            off_plane = np.abs(np.cross(u, [0, 0, 1.0]) @ np.array([shoulder, elbow, wrist, tip]).T)
            dims = dict(lower_arm=np.linalg.norm(a), forearm=np.linalg.norm(b),
                        shoulder_height=shoulder[2], shoulder_offset=shoulder @ u,
                        effector_forward=c @ u, effector_down=-c[2])
            return angles, dims, off_plane.max()

        measured = [angles_and_dims(p) for p in poses]
        dims = {k: float(measured[0][1][k]) for k in measured[0][1]}
        for _, d, off in measured:
            if off > _TOL or any(abs(d[k] - dims[k]) > _TOL for k in dims):
                raise ConfigError(f"{path}: the arm does not move like a uArm (its joints leave "
                                  "the vertical plane through the base axis, or its lengths change "
                                  "with the pose)")
        arm = ArmModel(**dims, limits=np.zeros((3, 2)), elbow_limits=np.zeros(2),
                       link_radii=np.zeros(4), reference_poses=np.zeros((0, 3)))
        self.parts = {BASE: [], **{name: [] for name in LINKS}}
        roots = dict(zip(LINKS, (turret, lower, fore, effector)))
        # only links with a surface must ride on a part; frames between joints need not
        for link in (k for k in self.robot.robot.links if k.visuals):
            owner = [name for name, root in roots.items() if root in self._ancestors(link.name)]
            # the deepest part root above the link carries it, unless the link moves on its own
            name = max(owner, key=lambda n: len(self._ancestors(roots[n])), default=BASE)
            self.parts[name].append(link.name)
        rel = {}  # link -> (part, link-in-part-frame transform)
        for (angles, _, _), p in zip(measured, poses):
            frames = dict(zip(LINKS, arm.link_frames(angles)))
            frames[BASE] = np.eye(4)
            for name, links in self.parts.items():
                for link in links:
                    T = np.linalg.inv(frames[name]) @ p[link]
                    if link not in rel:
                        rel[link] = (name, T)
                    elif not np.allclose(T, rel[link][1], atol=10 * _TOL):
                        raise ConfigError(f"{path}: link {link} moves unlike the {name} of a "
                                          "uArm (a joint turns it that o3dtrack's kinematics "
                                          "do not have)")
        self.link_in_part = rel
        return dims, lambda q: angles_and_dims(self.poses(q))[0]

    def _tool(self, effector, poses):
        below = [n for n in self._below(effector)
                 if n != effector and all(np.allclose(p[n][:3, :3], p[effector][:3, :3],
                                                      atol=_TOL) for p in poses)]
        named = [n for n in below if n.lower() in TOOL_NAMES]
        leaves = [n for n in below if not self.children.get(n)]
        pick = named or leaves
        if len(pick) != 1:
            raise ConfigError(f"{self.path}: cannot tell the tool point: name one link fixed to "
                              f"{effector} 'tool' (found {', '.join(pick) or 'no link'})")
        return pick[0]

    def limits(self, angles_of):
        """Limits on (B, L, R) (3, 2) and on the elbow 180 - L - R (2,), radians, from the
        joint limits through the linear map from joint values to angles."""
        q0 = self.configurations()[0]
        a0 = angles_of(q0)
        step = 1e-3
        A = np.column_stack([(angles_of(q0 + step * e) - a0) / step for e in np.eye(3)])
        for q in self.configurations()[1:]:
            if not np.allclose(angles_of(q), a0 + A @ (q - q0), atol=1e-4):
                raise ConfigError(f"{self.path}: the arm's angles are not linear in its joint "
                                  "values; o3dtrack's arms turn each joint about a fixed pin")
        rows = np.linalg.inv(A)  # q - q0 = rows @ (angles - a0)
        limits = np.full((3, 2), [-np.inf, np.inf])
        sum_lr = np.array([-np.inf, np.inf])  # limits on L + R
        patterns = {(1, 0, 0): 0, (0, 1, 0): 1, (0, 0, 1): 2, (0, 1, 1): 3}
        for i, row in enumerate(rows):
            scale = row[np.argmax(np.abs(row))]
            key = tuple(np.round(row / scale, 6) + 0.0)
            if key not in patterns:
                name = self.actuated[i]
                raise ConfigError(f"{self.path}: joint {name} couples B, L and R in a way "
                                  "o3dtrack cannot limit")
            bounds = (np.array([self.lo[i], self.hi[i]]) - q0[i]) / scale + key @ a0
            bounds.sort()
            target = sum_lr if patterns[key] == 3 else limits[patterns[key]]
            target[:] = [max(target[0], bounds[0]), min(target[1], bounds[1])]
        unbounded = ~np.isfinite(limits)
        limits[0][unbounded[0]] = np.array([-np.pi / 2, 3 * np.pi / 2])[unbounded[0]]
        limits[1][unbounded[1]] = np.array([-np.pi / 2, np.pi])[unbounded[1]]
        if unbounded[2].any():  # the forearm's own limits follow from the lower arm's and L + R
            derived = np.array([sum_lr[0] - limits[1, 1], sum_lr[1] - limits[1, 0]])
            limits[2][unbounded[2]] = derived[unbounded[2]]
        elbow = np.pi - np.array([min(sum_lr[1], limits[1, 1] + limits[2, 1]),
                                  max(sum_lr[0], limits[1, 0] + limits[2, 0])])
        return limits, np.clip(elbow, 0.0, np.pi)

    def meshes(self, trimesh):
        """Each part's visual geometry in the part's frame: (vertices, triangles, albedo)."""
        out = {}
        for name, links in self.parts.items():
            pieces = []
            for link in links:
                T = self.link_in_part[link][1]
                for visual in self.robot.link_map[link].visuals:
                    mesh = _visual_mesh(visual, self.robot, trimesh, self.path)
                    if mesh is not None:
                        v, f, albedo = mesh
                        pieces.append((v @ T[:3, :3].T + T[:3, 3], f, albedo))
            if pieces:
                offsets = np.cumsum([0] + [len(p[0]) for p in pieces[:-1]])
                out[name] = (np.concatenate([p[0] for p in pieces]),
                             np.concatenate([p[1] + o for p, o in zip(pieces, offsets)]),
                             np.concatenate([p[2] for p in pieces]))
        return out


def _visual_mesh(visual, robot, trimesh, path):
    """A visual's triangles in its link's frame, with a per-triangle albedo; None if empty."""
    g = visual.geometry
    if g is None:
        return None
    if g.mesh is not None:
        from yourdfpy import filename_handler_magic

        name = filename_handler_magic(g.mesh.filename, dir=str(path.parent))
        try:
            mesh = trimesh.load(name, force="mesh")
        except Exception as exc:  # trimesh raises whatever its format loaders raise
            raise ConfigError(f"{path}: cannot read mesh {g.mesh.filename}: {exc}") from None
        scale = np.broadcast_to(np.asarray(1.0 if g.mesh.scale is None else g.mesh.scale, float), 3)
        v = np.asarray(mesh.vertices, float) * scale
    elif g.box is not None:
        mesh = trimesh.creation.box(extents=g.box.size)
    elif g.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length)
    elif g.sphere is not None:
        mesh = trimesh.creation.icosphere(radius=g.sphere.radius)
    else:
        return None
    if g.mesh is None:
        v = np.asarray(mesh.vertices, float)
    f = np.asarray(mesh.faces, np.int64)
    if len(f) == 0:
        return None
    T = np.eye(4) if visual.origin is None else np.asarray(visual.origin, float)
    return v @ T[:3, :3].T + T[:3, 3], f, np.tile(_colour(visual, robot), (len(f), 1))


def _colour(visual, robot):
    """The visual's material colour (RGB), a named material's if it names one; dark grey else."""
    material = visual.material
    if material is not None and material.color is None and material.name:
        named = {m.name: m for m in robot.robot.materials}
        material = named.get(material.name, material)
    if material is not None and material.color is not None:
        return np.asarray(material.color.rgba, float)[:3]
    return np.array([0.10, 0.10, 0.11])


def _extension(path):
    """The attributes of an ``<o3dtrack>`` element in ``<robot>`` (module docstring)."""
    try:
        element = ET.parse(path).getroot().find("o3dtrack")
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"{path}: cannot read URDF: {exc}") from None
    return {} if element is None else dict(element.attrib)


def _numbers(text, path, what, count):
    try:
        values = [float(x) for x in text.split()]
    except ValueError:
        values = []
    if len(values) != count:
        raise ConfigError(f"{path}: <o3dtrack {what}> needs groups of {count} numbers, got {text!r}")
    return values


def default_reference_poses(arm):
    """Three poses to hold for calibration where the URDF names none: headings at a quarter,
    half and three quarters of B's range, the lower arm half way up its range and the elbow
    square, so that the links stand well apart (the forearm's own range and the elbow's bound it)."""
    (b0, b1), (l0, l1), (r0, r1) = arm.limits
    lower = (l0 + l1) / 2
    low = max(r0, np.pi - arm.elbow_limits[1] - lower)
    high = min(r1, np.pi - arm.elbow_limits[0] - lower)
    fore = float(np.clip(np.pi / 2 - lower, low, high))
    return np.array([[b0 + f * (b1 - b0), lower, fore] for f in (0.25, 0.5, 0.75)])


def link_radii_from_meshes(arm, meshes, samples=4000):
    """Each skeleton edge's tube radius (``links_mm``), measured: the median distance from the
    edge's part's surface to the edge, over an even spread of the surface (seeded)."""

    so, sh = arm.shoulder_offset, arm.shoulder_height
    edges = {"turret": ((0, 0, 0), (so, 0, sh)), "lower": ((0, 0, 0), (arm.lower_arm, 0, 0)),
             "fore": ((0, 0, 0), (arm.forearm, 0, 0)),
             "effector": ((0, 0, 0), (arm.effector_forward, 0, -arm.effector_down))}
    rng = np.random.default_rng(0)
    radii = []
    for name, edge in edges.items():
        points = surface_samples(*meshes[name][:2], samples, rng)
        radii.append(np.median(distance_to_segments(points, np.array([edge], float))[0]))
    return np.asarray(radii)


def mesh_area(vertices, triangles):
    """A triangle mesh's surface area (square metres for metres)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def surface_samples(vertices, triangles, count, rng, *, normals=False):
    """Points spread evenly over a triangle mesh by area (and the triangles' unit normals)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    pick = rng.choice(len(triangles), count, p=area / area.sum())
    s, t = rng.random((2, count))
    flip = s + t > 1
    s[flip], t[flip] = 1 - s[flip], 1 - t[flip]
    points = a[pick] + s[:, None] * (b - a)[pick] + t[:, None] * (c - a)[pick]
    if not normals:
        return points
    return points, cross[pick] / np.maximum(area[pick], 1e-18)[:, None]


# ---------------------------------------------------------------------------------- writing
def write_urdf(path, arm, parts, base, *, name=None):
    """Write an arm as a URDF with STL meshes (in ``meshes/`` beside it) that ``load_urdf``
    reads back as the same arm.

    The chain is base -B-> turret -L-> lower -> elbow (a level frame on a mimic of L) -R-> fore
    -> effector (level again, on a mimic of R) -> tool, so that each actuated joint's value is
    the arm model's angle (B less 90 degrees) and its limits are the arm's; the elbow's coupled limit
    and the calibration poses go in the ``<o3dtrack>`` element.

    Parameters
    ----------
    arm : o3dtrack.arm.model.ArmModel
    parts : dict of str to o3dtrack.sim.scene.Mesh
        A mesh for each of ``o3dtrack.arm.model.LINKS`` in that link's frame.
    base : o3dtrack.sim.scene.Mesh
        The static base, robot frame.
    """
    path = Path(path)
    _, trimesh = _import_yourdfpy(path)
    folder = path.parent / "meshes"
    folder.mkdir(parents=True, exist_ok=True)
    robot = ET.Element("robot", name=name or arm.name)

    def numbers(values):
        return " ".join(f"{float(x):.17g}" for x in values)

    def link(part, mesh=None):
        element = ET.SubElement(robot, "link", name=part)
        if mesh is None:
            return
        colours, group = np.unique(np.round(mesh.albedo, 4), axis=0, return_inverse=True)
        for k, colour in enumerate(colours):
            used, faces = np.unique(mesh.triangles[group.ravel() == k], return_inverse=True)
            file = folder / f"{part}_{k}.stl"
            trimesh.Trimesh(mesh.vertices[used], faces.reshape(-1, 3), process=False).export(file)
            visual = ET.SubElement(element, "visual", name=f"{part}_{k}")
            ET.SubElement(ET.SubElement(visual, "geometry"), "mesh",
                          filename=f"meshes/{file.name}")
            material = ET.SubElement(visual, "material", name=f"{part}_{k}")
            ET.SubElement(material, "color", rgba=numbers([*colour, 1.0]))

    def joint(joint_name, parent, child, xyz, axis=None, limit=None, mimic=None):
        element = ET.SubElement(robot, "joint", name=joint_name,
                                type="fixed" if axis is None else "revolute")
        ET.SubElement(element, "parent", link=parent)
        ET.SubElement(element, "child", link=child)
        ET.SubElement(element, "origin", xyz=numbers(xyz), rpy="0 0 0")
        if axis is not None:
            ET.SubElement(element, "axis", xyz=numbers(axis))
            ET.SubElement(element, "limit", lower=f"{limit[0]:.17g}", upper=f"{limit[1]:.17g}",
                          effort="1", velocity="1")
        if mimic is not None:
            ET.SubElement(element, "mimic", joint=mimic, multiplier="-1", offset="0")

    b, l, r = arm.limits
    link(BASE, base)
    link("turret", parts["turret"])
    link("lower", parts["lower"])
    link("elbow")
    link("fore", parts["fore"])
    link("effector", parts["effector"])
    link("tool")
    joint("B", BASE, "turret", (0, 0, 0), (0, 0, 1), b - np.pi / 2)
    joint("L", "turret", "lower", (arm.shoulder_offset, 0, arm.shoulder_height), (0, -1, 0), l)
    joint("elbow_level", "lower", "elbow", (arm.lower_arm, 0, 0), (0, -1, 0), -l[::-1], "L")
    joint("R", "elbow", "fore", (0, 0, 0), (0, 1, 0), r)
    joint("wrist_level", "fore", "effector", (arm.forearm, 0, 0), (0, 1, 0), -r[::-1], "R")
    joint("tool", "effector", "tool", (arm.effector_forward, 0, -arm.effector_down))
    poses = ", ".join(numbers(np.degrees(p).round(6)) for p in arm.reference_poses)
    ET.SubElement(robot, "o3dtrack", elbow_limits_deg=numbers(np.degrees(arm.elbow_limits)),
                  reference_poses_deg=poses)
    ET.indent(robot)
    ET.ElementTree(robot).write(path, xml_declaration=True, encoding="utf-8")
    return path
