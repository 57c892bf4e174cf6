"""The network, after the paper's Fig. 8: sparse conv and pooling stages, then a small dense head.

Input: the occupied 1 mm voxels, each with the value 1 and, so that the head knows *where* the
arm is and not only its shape, the voxel's position in the box scaled to [-1, 1] (CoordConv).
A strided sparse conv with a 4 mm footprint (one weight per 1 mm cell of it, so no detail is
averaged away) starts at 4 mm; stride-2 stages (sparse conv, sparse conv, max pool, sparse conv)
take the grid to 64 mm, with submanifold convs between; the 64 mm grid becomes a dense tensor
(a few hundred cells over the box the arm reaches) that two dense layers turn into the outputs. (At 1 m a D435 samples the arm every 2-3 mm, so submanifold convs
on the 1 and 2 mm grids would find few neighbours and cost the most.)

The cloud arrives turned so that the arm's heading points along +x; the outputs are B's
remainder from that heading, and L and R normalised to [-1, 1] over their limits (see
:class:`AngleCoder`): scaled targets train better than raw radians, and the network need not learn
the same arm shape at every heading.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from o3dtrack.cnn.voxels import VoxelGrid, heading_of_cloud, rotate_about_z
from o3dtrack.cnn.sparse import (SparseConv3d, SparseMaxPool3d, SparseReLU, SparseTensor,
                                 SubMConv3d)

DEFAULT_CHANNELS = (16, 32, 64, 96, 32)
_COARSEST = 64  # voxels per cell of the dense head's grid (64 mm at 1 mm voxels)


class ArmNet(nn.Module):
    """Sparse CNN regressing the arm's state from voxels of its cloud.

    Parameters
    ----------
    grid_size : sequence of 3 int
        Voxels along x, y, z of the input grid.
    channels : sequence of 5 int
        Channels at the 4, 8, 16, 32 and 64 mm levels.
    hidden : int
        Width of the dense head.
    """

    def __init__(self, grid_size, channels=DEFAULT_CHANNELS, hidden=128):
        super().__init__()
        self.channels = tuple(int(c) for c in channels)
        if len(self.channels) != 5:
            raise ValueError(f"Expected 5 level widths, got {len(self.channels)}")
        self.dense_shape = tuple(int(-(-int(n) // _COARSEST)) for n in grid_size)
        c0, c1, c2, c3, c4 = self.channels
        self.stages = nn.Sequential(
            SparseConv3d(4, c0, kernel_size=4), SparseReLU(),  # occupancy + 3 coordinates
            SubMConv3d(c0, c0), SparseReLU(),
            SparseConv3d(c0, c1), SparseReLU(), SubMConv3d(c1, c1), SparseReLU(),
            SparseConv3d(c1, c2), SparseReLU(), SubMConv3d(c2, c3), SparseReLU(),
            SparseMaxPool3d(), SubMConv3d(c3, c3), SparseReLU(),
            SparseConv3d(c3, c4), SparseReLU())
        cells = c4 * int(np.prod(self.dense_shape))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cells, hidden), nn.ReLU(),
                                  nn.Linear(hidden, 3))

    def forward(self, x):
        """Targets (batch, 3) of a SparseTensor of occupied voxels."""
        return self.head(self.stages(x).dense(self.dense_shape))


def input_from_voxels(voxel_sets, grid_size, dtype=torch.float32):
    """A SparseTensor batch from a list of (m_i, 3) integer voxel coordinate arrays.

    Features: 1, then each coordinate scaled to [-1, 1] over the grid.
    """
    coords = np.concatenate([np.concatenate([np.full((len(v), 1), b), v], axis=1)
                             for b, v in enumerate(voxel_sets)]).astype(np.int64)
    if len(coords) and (coords[:, 1:].min() < 0 or coords[:, 1:].max() >= (1 << 16) - 2):
        raise ValueError("Expected voxel coordinates in [0, 65534)")
    coords = torch.from_numpy(coords)
    scale = torch.as_tensor(np.asarray(grid_size, float) / 2.0, dtype=dtype)
    position = coords[:, 1:].to(dtype) / scale - 1.0
    features = torch.cat([torch.ones((len(coords), 1), dtype=dtype), position], dim=1)
    return SparseTensor(features, coords, len(voxel_sets))


class AngleCoder:
    """The network's targets from joint angles, and back.

    The cloud is first turned about the base axis so that the arm's heading seen in it
    (:func:`o3dtrack.cnn.voxels.heading_of_cloud`) points along +x: the network then sees every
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
    grid : o3dtrack.cnn.voxels.VoxelGrid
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
