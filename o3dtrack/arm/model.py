"""The arm model: forward and inverse kinematics, the skeleton graph and the joint limits.

Every number comes from a TOML file (``calib/uarm_swift_pro.toml`` by default), so another arm of
the same structure is another file, not another code path. Library units are metres and radians;
the file and error messages use millimetres and degrees, like the robot's API.

Joint state ``angles`` is ``(B, L, R)`` = ``(alpha0, alpha1, alpha2)``:
B is the base rotation (pi/2 points along +x), L the lower arm's elevation above horizontal, and
R the forearm's angle below horizontal (absolute, not relative to the lower arm).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from o3dtrack.arm.kernels import nearest_segment

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, from PyPI
    import tomli as tomllib

from o3dtrack.errors import ConfigError, JointLimitError

#: Skeleton edges between nodes P0 base, P1 shoulder, P2 elbow, P3 wrist, P4 tool.
EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
#: The arm's key points, in the order :meth:`ArmModel.key_points` gives them: the skeleton's nodes
#: and the end effector's corner, where it turns down from the wrist toward the tool
#: (P4 = P3 + forward u - down z).
KEY_POINTS = ("base", "shoulder", "elbow", "wrist", "corner", "tool")
#: Where the skeleton's nodes P0..P4 stand among the key points.
NODES = np.array([0, 1, 2, 3, 5])
ANGLE_NAMES = ("alpha0", "alpha1", "alpha2")
#: The rigid moving parts, in the order :meth:`ArmModel.link_frames` gives their frames: the block
#: turning with B on the base, the lower arm, the forearm and the end effector.
LINKS = ("turret", "lower", "fore", "effector")

_DIMENSIONS = (
    "lower_arm", "forearm", "shoulder_height", "shoulder_offset", "effector_forward", "effector_down",
)


@dataclass(frozen=True)
class ArmModel:
    """A 3-DOF arm of the uArm Swift Pro's structure.

    Parameters
    ----------
    lower_arm, forearm : float, metres
        Link lengths P1-P2 and P2-P3.
    shoulder_height, shoulder_offset : float, metres
        P1 above the table and forward of the base axis.
    effector_forward, effector_down : float, metres
        P3 -> P4 offset, horizontal then vertical.
    limits : ndarray, shape (3, 2), radians
        Lower and upper limit of (B, L, R).
    elbow_limits : ndarray, shape (2,), radians
        Limits of the coupled angle pi - L - R.
    link_radii : ndarray, shape (4,), metres
        Each skeleton edge seen as a tube: about the distance from the edge to the surface a
        camera sees.
    reference_poses : ndarray, shape (k, 3), radians
        Poses to hold for calibration.
    base_radius, base_height : float or None, metres
        The static base, below the part that turns with B (None where the description has none).
    surface : dict of str to float, metres
        Shape of the arm's surface, used by the simulator only.
    name : str
    meshes : dict of str to tuple, optional
        The arm's surface as a URDF gave it (``o3dtrack.arm.urdf``): for the static ``base`` (robot
        frame) and each of :data:`LINKS` (its link's frame), (vertices (n, 3) metres, triangles
        (m, 3) int, albedo (m, 3) RGB). None for a TOML description.
    """

    lower_arm: float
    forearm: float
    shoulder_height: float
    shoulder_offset: float
    effector_forward: float
    effector_down: float
    limits: np.ndarray
    elbow_limits: np.ndarray
    link_radii: np.ndarray
    reference_poses: np.ndarray
    base_radius: float | None = None
    base_height: float | None = None
    surface: dict = field(default_factory=dict)
    name: str = "arm"
    meshes: dict | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_toml(cls, path):
        """Read an arm description from a TOML file (``calib/uarm_swift_pro.toml`` is the
        bundled one; :func:`o3dtrack.arm.loader.load_arm` also reads URDFs)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: arm description not found") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read arm description: {exc}") from None
        try:
            dims = {k: float(data["dimensions_mm"][k]) / 1000.0 for k in _DIMENSIONS}
            limits = np.radians([data["limits_deg"][k] for k in ANGLE_NAMES]).astype(float)
            elbow = np.radians(data["limits_deg"]["elbow"]).astype(float)
            radii = np.asarray(data["links_mm"]["radius"], dtype=float) / 1000.0
            poses = np.radians(np.asarray(data["calibration"]["reference_poses_deg"], dtype=float))
            base = {f"base_{k}": float(data["base_mm"][k]) / 1000.0 for k in ("radius", "height")} \
                if "base_mm" in data else {}
            surface = {k: float(v) / 1000.0 for k, v in data.get("surface_mm", {}).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: missing or malformed entry {exc}") from None
        if limits.shape != (3, 2) or elbow.shape != (2,):
            raise ConfigError(f"{path}: each limit must be a [low, high] pair")
        if radii.shape != (len(EDGES),):
            raise ConfigError(f"{path}: links_mm.radius needs {len(EDGES)} numbers, one per edge")
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ConfigError(f"{path}: calibration.reference_poses_deg must be [B, L, R] triples")
        numbers = [*dims.values(), *limits.ravel(), *elbow, *radii, *poses.ravel()]
        if not np.isfinite(numbers).all():
            raise ConfigError(f"{path}: every number must be finite")
        for name in ("lower_arm", "forearm"):  # the links: the others are offsets, any sign
            if dims[name] <= 0:
                raise ConfigError(f"{path}: dimensions_mm.{name} = {dims[name] * 1000:g} (a link's "
                                  "length must be positive)")
        if (radii <= 0).any():
            raise ConfigError(f"{path}: links_mm.radius must be positive")
        if (limits[:, 0] >= limits[:, 1]).any() or elbow[0] >= elbow[1]:
            raise ConfigError(f"{path}: each limit must be [low, high] with low < high")
        return cls(**dims, limits=limits, elbow_limits=elbow, link_radii=radii,
                   reference_poses=poses, **base, surface=surface,
                   name=str(data.get("name", path.stem)))

    # ------------------------------------------------------------------ kinematics
    def heading(self, angles):
        """The horizontal unit vector u the arm points along, shape (..., 3), of angles (..., 3)."""
        theta = _check_angles_shape(angles)[..., 0] - np.pi / 2
        return np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=-1)

    def key_points(self, angles, *, jacobian=False):
        """The key points (:data:`KEY_POINTS`) in the robot frame, and optionally their Jacobian.

        Parameters
        ----------
        angles : array_like, shape (..., 3), radians
            (B, L, R) for one or many states.
        jacobian : bool
            Also return the derivatives with respect to (B, L, R).

        Returns
        -------
        points : ndarray, shape (..., 6, 3), metres
            P0 base, P1 shoulder, P2 elbow, P3 wrist, the effector's corner, P4 tool.
        jac : ndarray, shape (..., 6, 3, 3), metres per radian
            ``jac[..., k, :, j]`` is the derivative of point k by angle j (with ``jacobian``).
        """
        angles = _check_angles_shape(angles)
        b, l, r = np.moveaxis(angles, -1, 0)
        u = self.heading(angles)
        z = np.array([0.0, 0.0, 1.0])
        cos_l, sin_l = np.cos(l)[..., None], np.sin(l)[..., None]
        cos_r, sin_r = np.cos(r)[..., None], np.sin(r)[..., None]
        shoulder = self.shoulder_offset * u + self.shoulder_height * z
        elbow = shoulder + self.lower_arm * (cos_l * u + sin_l * z)
        wrist = elbow + self.forearm * (cos_r * u - sin_r * z)
        corner = wrist + self.effector_forward * u
        tool = corner - self.effector_down * z
        points = np.stack([np.zeros_like(u), shoulder, elbow, wrist, corner, tool], axis=-2)
        if not jacobian:
            return points
        v = np.stack([-u[..., 1], u[..., 0], u[..., 2]], axis=-1)  # u turned a right angle about z
        jac = np.zeros(points.shape + (3,))
        # turning B moves each point about the base axis by its distance along u
        jac[..., 0] = (points @ u[..., :, None]) * v[..., None, :]
        jac[..., 2:, :, 1] = (self.lower_arm * (-sin_l * u + cos_l * z))[..., None, :]
        jac[..., 3:, :, 2] = (self.forearm * (-sin_r * u - cos_r * z))[..., None, :]
        return points, jac

    def link_frames(self, angles):
        """Each moving part's frame (link -> robot), shape (..., 4, 4, 4), in :data:`LINKS` order.

        Every frame's y axis is the joint axis v (u turned a right angle about z), so a part's
        shape is the same at every pose. The turret and the end effector (which the parallelograms
        keep level) have x along u and z up, at the base axis and at the wrist; the lower arm and
        the forearm have x along the link from its first joint (the shoulder, the elbow).
        """
        angles = _check_angles_shape(angles)
        return self._link_frames(angles, self.key_points(angles))

    def _link_frames(self, angles, key):
        u = self.heading(angles)
        v = np.stack([-u[..., 1], u[..., 0], u[..., 2]], axis=-1)
        z = np.zeros_like(u)
        z[..., 2] = 1.0
        cos_l, sin_l = np.cos(angles[..., 1])[..., None], np.sin(angles[..., 1])[..., None]
        cos_r, sin_r = np.cos(angles[..., 2])[..., None], np.sin(angles[..., 2])[..., None]
        frames = np.zeros(angles.shape[:-1] + (len(LINKS), 4, 4))
        # x along each part, y the joint axis v, z = x cross v (for the level parts: z up)
        axes = ((u, z), (cos_l * u + sin_l * z, cos_l * z - sin_l * u),
                (cos_r * u - sin_r * z, cos_r * z + sin_r * u), (u, z))
        for k, ((x, up), origin) in enumerate(zip(axes, (key[..., 0, :], key[..., 1, :],
                                                         key[..., 2, :], key[..., 3, :]))):
            frames[..., k, :3, 0], frames[..., k, :3, 1], frames[..., k, :3, 2] = x, v, up
            frames[..., k, :3, 3] = origin
            frames[..., k, 3, 3] = 1.0
        return frames

    def link_motion(self, angles, key=None):
        """Each link's frame and how its points move with each angle, for one state.

        Parameters
        ----------
        angles : array_like, shape (3,), radians
        key : ndarray, shape (6, 3), optional
            :meth:`key_points` at ``angles``, where the caller has them already.

        Returns
        -------
        frames : ndarray, shape (4, 4, 4)
            :meth:`link_frames`.
        omega, offset : ndarray, shape (4, 3, 3), [link, angle, xyz]
            A point p fixed to link k moves with angle j at ``cross(omega[k, j], p) +
            offset[k, j]`` (metres per radian): B turns every link about the base axis, L turns
            the lower arm about the shoulder and carries the forearm and effector along, R turns
            the forearm about the elbow and carries the effector (which stays level).
        """
        angles = _check_angles_shape(angles)
        key = self.key_points(angles) if key is None else key
        frames = self._link_frames(angles, key)
        shoulder, elbow, wrist = key[1], key[2], key[3]
        v = frames[0, :3, 1]

        def v_cross(p):  # v is horizontal
            return np.array([v[1] * p[2], -v[0] * p[2], v[0] * p[1] - v[1] * p[0]])

        omega, offset = np.zeros((len(LINKS), 3, 3)), np.zeros((len(LINKS), 3, 3))
        omega[:, 0] = [0.0, 0.0, 1.0]
        omega[1, 1], offset[1, 1] = -v, v_cross(shoulder)
        offset[2:, 1] = -v_cross(elbow - shoulder)
        omega[2, 2], offset[2, 2] = v, -v_cross(elbow)
        offset[3, 2] = v_cross(wrist - elbow)
        return frames, omega, offset

    def nodes_from_angles(self, angles):
        """Skeleton nodes P0..P4 in the robot frame.

        Parameters
        ----------
        angles : array_like, shape (..., 3), radians
            (B, L, R) for one or many states.

        Returns
        -------
        nodes : ndarray, shape (..., 5, 3), metres
        """
        return self.key_points(angles)[..., NODES, :]

    def base_zone(self, margin=0.005):
        """The space above the static base only the arm can be in: (radius, bottom, top), metres,
        a cylinder about the base axis from ``margin`` above the base's top (depth noise and
        calibration error must not bring the base's own top face in) to the shoulder plus the
        base-shoulder link's radius; None where the description gives no base. It holds the
        block that turns with B and the lower arm's root."""
        if self.base_radius is None or self.base_height is None:
            return None
        return self.base_radius, self.base_height + margin, self.shoulder_height + self.link_radii[0]

    def in_base_zone(self, points, margin=0.005):
        """Which points (n, 3), robot frame, lie in :meth:`base_zone` (all False without one)."""
        points = np.asarray(points)
        zone = self.base_zone(margin)
        if zone is None:
            return np.zeros(len(points), bool)
        radius, bottom, top = zone
        z = points[:, 2]
        return (points[:, 0] ** 2 + points[:, 1] ** 2 < radius ** 2) & (z > bottom) & (z < top)

    def link_points(self, points):
        """The points (n, 3), robot frame, that lie on the links: the cloud less what lies in
        :meth:`base_zone` (the turning block and the lower arm's root). The skeleton has no model
        of that block's shape, so its points would draw the links toward it."""
        points = np.asarray(points)
        return points[~self.in_base_zone(points)]

    def tool_from_angles(self, angles):
        """Tool position P4, shape (..., 3) metres, of angles shape (..., 3) radians."""
        return self.nodes_from_angles(angles)[..., 4, :]

    def angles_from_tool(self, tool):
        """Inverse kinematics: (B, L, R) in radians that put P4 at ``tool`` (elbow up).

        Parameters
        ----------
        tool : array_like, shape (..., 3), metres

        Raises
        ------
        JointLimitError
            If a position is out of the arm's reach.
        """
        tool = np.asarray(tool, dtype=float)
        if tool.shape[-1:] != (3,):
            raise ValueError(f"Expected tool positions of shape (..., 3), got {tool.shape}")
        theta = np.arctan2(tool[..., 1], tool[..., 0])
        s = np.hypot(tool[..., 0], tool[..., 1]) - self.shoulder_offset - self.effector_forward
        h = tool[..., 2] + self.effector_down - self.shoulder_height
        d = np.hypot(s, h)
        a, c = self.lower_arm, self.forearm
        cos_gamma = (a * a + d * d - c * c) / (2 * a * np.maximum(d, 1e-12))
        if np.any(np.abs(cos_gamma) > 1):
            raise JointLimitError("tool position out of the arm's reach")
        lower = np.arctan2(h, s) + np.arccos(cos_gamma)
        fx = s - a * np.cos(lower)
        fz = h - a * np.sin(lower)
        return np.stack([theta + np.pi / 2, lower, np.arctan2(-fz, fx)], axis=-1)

    # ------------------------------------------------------------------ limits
    def within_limits(self, angles):
        """Boolean array, shape (...), True where every limit holds."""
        angles = _check_angles_shape(angles)
        ok = np.all((angles >= self.limits[:, 0]) & (angles <= self.limits[:, 1]), axis=-1)
        elbow = np.pi - angles[..., 1] - angles[..., 2]
        return ok & (elbow >= self.elbow_limits[0]) & (elbow <= self.elbow_limits[1])

    def check_angles(self, angles):
        """Return ``angles`` as a float array if all are within the limits, else raise.

        Raises
        ------
        JointLimitError
            Naming the first angle out of range, its value and its range, in degrees.
        """
        angles = _check_angles_shape(angles)
        flat = angles.reshape(-1, 3)
        for i, name in enumerate(ANGLE_NAMES):
            low, high = self.limits[i]
            bad = (flat[:, i] < low) | (flat[:, i] > high) | ~np.isfinite(flat[:, i])
            if bad.any():
                value = np.degrees(flat[bad, i][0])
                raise JointLimitError(
                    f"{name} = {value:.2f} deg is outside its range "
                    f"[{np.degrees(low):.2f}, {np.degrees(high):.2f}] deg")
        elbow = np.pi - flat[:, 1] - flat[:, 2]
        bad = (elbow < self.elbow_limits[0]) | (elbow > self.elbow_limits[1])
        if bad.any():
            low, high = np.degrees(self.elbow_limits)
            raise JointLimitError(
                f"180 - alpha1 - alpha2 = {np.degrees(elbow[bad][0]):.2f} deg is outside its range "
                f"[{low:.2f}, {high:.2f}] deg")
        return angles


def distance_to_segments(points, segments):
    """Distance from each point to the nearest of some segments, which one, and where along it.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    segments : ndarray, shape (..., s, 2, 3)
        Start and end of each segment, for one or a batch of states.

    Returns
    -------
    distance : ndarray, shape (..., n)
    which : ndarray, shape (..., n), int
    along : ndarray, shape (..., n), in [0, 1]: 0 at the segment's start, 1 at its end
    """
    if segments.ndim == 3 and np.ndim(points) == 2 and len(segments):  # one state: compiled

        return nearest_segment(np.ascontiguousarray(points, float),
                               np.ascontiguousarray(segments[:, 0], float),
                               np.ascontiguousarray(segments[:, 1], float))
    a, b = segments[..., 0, :], segments[..., 1, :]
    ab = b - a
    rel = points[..., :, None, :] - a[..., None, :, :]  # (..., n, s, 3)
    length2 = np.einsum("...sj,...sj->...s", ab, ab)[..., None, :]
    t = np.clip(np.einsum("...nsj,...sj->...ns", rel, ab) / length2, 0, 1)
    d = np.linalg.norm(rel - t[..., None] * ab[..., None, :, :], axis=-1)
    which = d.argmin(axis=-1)[..., None]
    pick = lambda x: np.take_along_axis(x, which, axis=-1)[..., 0]  # noqa: E731
    return pick(d), which[..., 0], pick(t)


def segment_distances(points, nodes):
    """Distance of each point to the nearest skeleton edge, that edge, and where along it.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
    nodes : ndarray, shape (5, 3)

    Returns
    -------
    distance : ndarray, shape (n,)
    edge : ndarray, shape (n,), int
    along : ndarray, shape (n,), in [0, 1]: 0 at the edge's first node, 1 at its second
    """
    return distance_to_segments(points, nodes[EDGES])


def _check_angles_shape(angles):
    angles = np.asarray(angles, dtype=float)
    if angles.shape[-1:] != (3,):
        raise ValueError(f"Expected angles of shape (..., 3), got {angles.shape}")
    return angles


def azimuth_deg(camera):
    """Base angle B (degrees) at which the arm points at ``camera`` (anything with a ``cam2robot``
    (4, 4)): toward where it stands, seen from above."""
    x, y = camera.cam2robot[:2, 3]
    return float(np.degrees(np.arctan2(y, x)) + 90.0)
