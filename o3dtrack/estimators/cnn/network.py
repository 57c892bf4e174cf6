"""The network, after the paper's Fig. 8: sparse conv and pooling stages, then a small dense head.

Input: the occupied 1 mm voxels, each with the value 1 and, so that the head knows *where* the
arm is and not only its shape, the voxel's position in the box scaled to [-1, 1] (CoordConv).
A strided sparse conv with an 8 mm footprint (one weight per 1 mm cell of it, so no detail is
averaged away) starts at 8 mm; stride-2 stages (sparse conv, max pool, sparse conv) take the grid
to 64 mm, with submanifold convs between; the 64 mm grid becomes a dense tensor (a few hundred
cells over the box the arm reaches) that two dense layers turn into the outputs. At 1 m a D435
samples the arm every 2-3 mm, so finer levels find few neighbours: a 4 mm start (``patch=4``,
which a model directory of format 0 holds, ``o3dtrack.tracking.models.FORMAT``) fills 1.4 cells
in 64 with 1 mm voxels, and its 4 mm level costs time without adding accuracy.

The cloud arrives turned so that the arm's heading points along +x; the outputs are B's
remainder from that heading, and L and R normalised to [-1, 1] over their limits (see
:class:`AngleCoder`): scaled targets train better than raw radians, and the network need not learn
the same arm shape at every heading.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from o3dtrack.estimators.cnn.sparse import (
    SparseConv3d,
    SparseMaxPool3d,
    SparseReLU,
    SparseTensor,
    SubMConv3d,
)
from o3dtrack.estimators.cnn.voxels import VoxelGrid, heading_of_cloud, rotate_about_z

#: Stage widths by patch size (the 4-voxel network is the one of a format-0 model directory).
WIDTHS = {4: (16, 32, 64, 96, 32), 8: (16, 32, 48, 32)}
DEFAULT_PATCH = 8
DEFAULT_CHANNELS = WIDTHS[DEFAULT_PATCH]
_COARSEST = 64  # voxels per cell of the dense head's grid (64 mm at 1 mm voxels)


def check_widths(channels, patch):
    """Raise ValueError unless ``channels`` suits an ArmNet with a ``patch``-voxel first conv."""
    if int(patch) not in (2, 4, 8, 16):
        raise ValueError(f"Expected a patch of 2, 4, 8 or 16 voxels, got {patch}")
    expected = int(np.log2(16 // int(patch))) + 3
    if len(channels) != expected or min(channels) < 1:
        raise ValueError(f"Expected {expected} positive stage widths for a patch of {patch} voxels, "
                         f"got {list(channels)}")


class ArmNet(nn.Module):
    """Sparse CNN regressing the arm's state from voxels of its cloud.

    Parameters
    ----------
    grid_size : sequence of 3 int
        Voxels along x, y, z of the input grid.
    channels : sequence of int
        Channels of each stage: the patch level, every level up to 16 mm (one more there, for the
        widening submanifold conv), and 64 mm. ``log2(16 / patch) + 3`` values: 5 for a 4-voxel
        patch (4, 8, 16, 32, 64 mm), 4 for an 8-voxel one (8, 16, 32, 64 mm).
    hidden : int
        Width of the dense head.
    patch : int
        Footprint of the first, strided conv in voxels (2, 4, 8 or 16): the finest level the
        submanifold convs see. Each of its 1 mm cells has its own weight, so no detail is averaged
        away; a larger patch costs fewer active cells downstream.
    """

    def __init__(self, grid_size, channels=DEFAULT_CHANNELS, hidden=128, patch=DEFAULT_PATCH):
        super().__init__()
        check_widths(channels, patch)
        self.channels, self.patch = tuple(int(c) for c in channels), int(patch)
        self.dense_shape = tuple(int(-(-int(n) // _COARSEST)) for n in grid_size)
        c = self.channels
        layers = [SparseConv3d(4, c[0], kernel_size=self.patch), SparseReLU(),  # occupancy + xyz
                  SubMConv3d(c[0], c[0]), SparseReLU()]
        i, level = 0, self.patch
        while level < 16:
            level *= 2
            layers += [SparseConv3d(c[i], c[i + 1]), SparseReLU()]
            i += 1
            widen = i + 1 if level == 16 else i
            layers += [SubMConv3d(c[i], c[widen]), SparseReLU()]
            i = widen
        layers += [SparseMaxPool3d(), SubMConv3d(c[i], c[i]), SparseReLU(),
                   SparseConv3d(c[i], c[i + 1]), SparseReLU()]
        self.stages = nn.Sequential(*layers)
        cells = c[-1] * int(np.prod(self.dense_shape))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cells, hidden), nn.ReLU(),
                                  nn.Linear(hidden, 3))

    def forward(self, x):
        """Targets (batch, 3) of a SparseTensor of occupied voxels."""
        y = self.stages(x)
        # The head's first layer reads the flattened dense (C, X, Y, Z) grid; only the few
        # active cells are non-zero, so their columns of its weight do all the work.
        _, first, *rest = self.head  # Flatten, Linear, ReLU, Linear
        b, i, j, k = y.coords.unbind(1)
        _, Y, Z = self.dense_shape
        columns = self._head_columns().index_select(0, (i * Y + j) * Z + k)  # (m, C, hidden)
        per_cell = torch.bmm(y.features[:, None, :], columns)[:, 0]
        out = first.bias.expand(x.batch_size, -1).index_add(0, b, per_cell)
        for layer in rest:
            out = layer(out)
        return out

    def _head_columns(self):
        """The head's first weight as (cell, channel, hidden); in inference a contiguous copy,
        kept until the weights change (gathering cells from the Linear's own layout is strided
        and costs ten times as much)."""
        weight = self.head[1].weight
        cells = weight.view(weight.shape[0], -1, int(np.prod(self.dense_shape))).permute(2, 1, 0)
        if torch.is_grad_enabled():
            return cells
        key = (weight._version, weight.data_ptr())
        if getattr(self, "_columns_key", None) != key:
            self._columns, self._columns_key = cells.detach().contiguous(), key
        return self._columns


def input_from_voxels(voxel_sets, grid_size, dtype=torch.float32):
    """A SparseTensor batch from a list of (m_i, 3) integer voxel coordinate arrays.

    Features: 1, then each coordinate scaled to [-1, 1] over the grid.
    """
    coords = np.empty((sum(len(v) for v in voxel_sets), 4), dtype=np.int64)
    start = 0
    for b, v in enumerate(voxel_sets):
        coords[start:start + len(v), 0] = b
        coords[start:start + len(v), 1:] = v
        start += len(v)
    if len(coords) and (coords[:, 1:].min() < 0 or coords[:, 1:].max() >= (1 << 16) - 2):
        raise ValueError("Expected voxel coordinates in [0, 65534)")
    features = np.ones((len(coords), 4), dtype=np.float64)
    features[:, 1:] = coords[:, 1:] / (np.asarray(grid_size, float) / 2.0) - 1.0
    return SparseTensor(torch.from_numpy(features).to(dtype), torch.from_numpy(coords),
                        len(voxel_sets))


class AngleCoder:
    """The network's targets from joint angles, and back.

    The cloud is first turned about the base axis so that the arm's heading seen in it
    (:func:`o3dtrack.estimators.cnn.voxels.heading_of_cloud`) points along +x: the network then sees every
    heading as B = 90 deg and learns L and R once for all of them, plus the small remainder of B.
    Targets: (B - heading) / ``b_scale``, and L and R scaled to [-1, 1] over their limits.
    """

    def __init__(self, limits, b_scale=np.radians(10.0)):
        limits = np.asarray(limits, float)
        self.limits = limits
        self.b_scale = float(b_scale)
        self.mid = (limits[1:, 0] + limits[1:, 1]) / 2
        self.half = (limits[1:, 1] - limits[1:, 0]) / 2

    def encode(self, angles, heading):
        """Targets (n, 3) of angles (n, 3) radians seen at headings (n,) radians."""
        angles = np.atleast_2d(angles)
        return np.concatenate([((angles[:, 0] - heading) / self.b_scale)[:, None],
                               (angles[:, 1:] - self.mid) / self.half], axis=1)

    def decode(self, targets, heading):
        """Angles (n, 3) radians of network outputs (n, 3) at headings (n,) radians."""
        targets = np.atleast_2d(targets)
        return np.concatenate([(np.asarray(heading) + targets[:, 0] * self.b_scale)[:, None],
                               targets[:, 1:] * self.half + self.mid], axis=1)


class CloudCoder:
    """Clouds to network inputs, and network outputs to angles: everything the network assumes.

    Parameters
    ----------
    grid : o3dtrack.estimators.cnn.voxels.VoxelGrid
    angles : AngleCoder
    min_radius : float, metres
        Points nearer the base axis than this do not count for the heading.
    """

    def __init__(self, grid, angles, min_radius):
        self.grid, self.angle_coder, self.min_radius = grid, angles, float(min_radius)

    @classmethod
    def for_arm(cls, arm):
        # past the base: 1.5 x the base edge's tube radius
        return cls(VoxelGrid.for_arm(arm), AngleCoder(arm.limits), 1.5 * arm.link_radii[0])

    def to_dict(self):
        return {"grid": self.grid.to_dict(), "limits_rad": self.angle_coder.limits.tolist(),
                "b_scale_rad": self.angle_coder.b_scale, "min_radius_m": self.min_radius}

    @classmethod
    def from_dict(cls, data):
        return cls(VoxelGrid.from_dict(data["grid"]),
                   AngleCoder(data["limits_rad"], data["b_scale_rad"]), data["min_radius_m"])

    def inputs(self, clouds):
        """(SparseTensor batch, headings (n,) radians) of clouds (robot frame)."""
        headings = np.array([heading_of_cloud(c, self.min_radius) for c in clouds])
        voxels = [self.grid.voxels_from_cloud(rotate_about_z(c, np.pi / 2 - h))
                  for c, h in zip(clouds, headings)]
        return input_from_voxels(voxels, self.grid.size), headings

    def targets(self, angles, headings):
        return torch.as_tensor(self.angle_coder.encode(angles, headings), dtype=torch.float32)

    def angles(self, outputs, headings):
        return self.angle_coder.decode(np.asarray(outputs, dtype=float), headings)
