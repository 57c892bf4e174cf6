"""Sparse 3D convolution written with plain PyTorch ops (trains and runs on a CPU-only wheel).

A sparse tensor is a set of active voxels: integer coordinates ``(n, 4)`` = (batch, x, y, z) and
features ``(n, C)``. A convolution builds a *rulebook* -- for every output voxel and kernel offset, the input voxel it reads -- from the
coordinates (int64 hash keys; neighbours through a dense window around the voxels, or sorted keys
and ``searchsorted``); it then gathers the inputs and applies all offsets' weights in one matmul. Autograd differentiates gather, matmul and ``index_add`` as they
are, so no custom backward is needed.

Weights have spconv's layout, ``(C_out, kx, ky, kz, C_in)``, so the same tensors load into
spconv's layers (``o3dtrack.cnn.network`` does it for the optional spconv backend).

Layers:

- :class:`SubMConv3d`: submanifold convolution, kernel 3, stride 1: outputs only at the input's
  active voxels, so the sparsity pattern is kept through the layer.
- :class:`SparseConv3d`: strided convolution, kernel k = stride k: each active voxel feeds the one
  output voxel covering it; the grid becomes k times coarser.
- :class:`SparseMaxPool3d`: the same footprint as the strided convolution, maximum per channel over
  the active voxels only.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import nn

_BITS = 16  # bits per axis in a hash key: grids up to 2**16 - 2 voxels wide, 2**15 samples a batch


@dataclass
class SparseTensor:
    """Active voxels of a batch of sparse grids.

    Attributes
    ----------
    features : Tensor, shape (n, C), float
    coords : Tensor, shape (n, 4), int64
        (batch, x, y, z) of each active voxel, unique, each axis in [0, 2**16 - 2), batch below 2**15.
    batch_size : int
    cache : dict
        Rulebooks already built for these coordinates (shared by the layers that use them).
    """

    features: torch.Tensor
    coords: torch.Tensor
    batch_size: int
    cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if self.coords.ndim != 2 or self.coords.shape[1] != 4:
            raise ValueError(f"Expected coords of shape (n, 4), got {tuple(self.coords.shape)}")
        if len(self.features) != len(self.coords):
            raise ValueError(f"Expected one feature row per voxel, got {len(self.features)} rows "
                             f"for {len(self.coords)} voxels")
        if self.batch_size >= 1 << (63 - 3 * _BITS):
            raise ValueError(f"Expected a batch below {1 << (63 - 3 * _BITS)}, got {self.batch_size}")

    def replace(self, features):
        """The same voxels with other features (the rulebook cache is shared)."""
        return SparseTensor(features, self.coords, self.batch_size, self.cache)

    def dense(self, shape):
        """A dense (batch, C, *shape) tensor with zeros at the inactive voxels."""
        out = self.features.new_zeros((self.batch_size, *shape, self.features.shape[1]))
        b, x, y, z = self.coords.unbind(1)
        out[b, x, y, z] = self.features
        return out.permute(0, 4, 1, 2, 3)


def keys_from_coords(coords):
    """int64 hash keys of (n, 4) voxel coordinates (batch, x, y, z): unique per voxel.

    Each spatial axis is stored plus one, so a neighbour's key is the key plus a constant (no
    borrow between the fields for offsets of -1).
    """
    c = coords.long()
    return ((c[:, 0] << _BITS | (c[:, 1] + 1)) << _BITS | (c[:, 2] + 1)) << _BITS | (c[:, 3] + 1)


_OFFSETS3 = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)))  # x slowest, z fastest
_OFFSET_KEYS3 = (_OFFSETS3[:, 0] << 2 * _BITS) + (_OFFSETS3[:, 1] << _BITS) + _OFFSETS3[:, 2]


_WINDOW_CELLS = 1 << 25  # largest dense lookup window (int64 cells) before falling back to sorting


def _submanifold_rulebook(x):
    """Neighbour table (n, 27): index of the voxel at each kernel offset, or n where there is none.

    Voxel indices are written into a dense window around each sample's voxels (its bounding box,
    padded by one), and each neighbour is read at a constant offset in that window: n x 27 reads,
    no search. A sample whose window would be huge (scattered clutter) falls back to hashing:
    sorted keys and ``searchsorted``.
    """
    if "subm3" not in x.cache:
        n = len(x.coords)
        coords = x.coords
        batch = coords[:, 0]
        low = torch.full((x.batch_size, 3), 1 << _BITS, dtype=torch.long)
        low = low.scatter_reduce(0, batch[:, None].expand(-1, 3), coords[:, 1:], reduce="amin")
        high = torch.zeros((x.batch_size, 3), dtype=torch.long)
        high = high.scatter_reduce(0, batch[:, None].expand(-1, 3), coords[:, 1:], reduce="amax")
        dims = (high - low + 3).clamp(min=1)  # padded by one cell on each side
        volume = dims.prod(dim=1)
        if int(volume.sum()) > _WINDOW_CELLS:
            x.cache["subm3"] = _hashed_neighbours(x)
            return x.cache["subm3"]
        start = torch.cumsum(volume, 0) - volume
        local = coords[:, 1:] - low[batch] + 1
        d = dims[batch]
        flat = start[batch] + (local[:, 0] * d[:, 1] + local[:, 1]) * d[:, 2] + local[:, 2]
        window = torch.full((int(volume.sum()),), n, dtype=torch.long)
        window[flat] = torch.arange(n)
        step = torch.stack([d[:, 1] * d[:, 2], d[:, 2], torch.ones_like(d[:, 2])], dim=1)  # (n, 3)
        shift = step @ _OFFSETS3.T  # (n, 27)
        x.cache["subm3"] = window[flat[:, None] + shift]
    return x.cache["subm3"]


def _hashed_neighbours(x):
    """The neighbour table of _submanifold_rulebook by hashing (any extent, slower)."""
    n = len(x.coords)
    keys = keys_from_coords(x.coords)
    sorted_keys, order = torch.sort(keys)
    queries = (keys[:, None] + _OFFSET_KEYS3[None]).reshape(-1)
    pos = torch.searchsorted(sorted_keys, queries).clamp_(max=n - 1)
    found = sorted_keys[pos] == queries
    return torch.where(found, order[pos], n).reshape(n, 27)


def _downsample_rulebook(x, k):
    """Coarse voxels for a k x k x k footprint with stride k.

    Returns the coarse voxels (m, 4), each fine voxel's coarse index (n,) and its cell in the
    footprint (n,), and the neighbour table (m, k**3): the fine voxel at each cell of the footprint
    (x slowest, as in the weights), or n where there is none.
    """
    name = f"down{k}"
    if name not in x.cache:
        n = len(x.coords)
        coarse = x.coords.clone()
        coarse[:, 1:] = torch.div(coarse[:, 1:], k, rounding_mode="floor")
        unique_keys, out_of_in = torch.unique(keys_from_coords(coarse), return_inverse=True)
        first = torch.full((len(unique_keys),), n, dtype=torch.long)
        first = first.scatter_reduce(0, out_of_in, torch.arange(n), reduce="amin")
        out_coords = coarse[first]
        corner = x.coords[:, 1:] - k * coarse[:, 1:]
        offset_of_in = (corner[:, 0] * k + corner[:, 1]) * k + corner[:, 2]
        table = torch.full((len(unique_keys), k ** 3), n, dtype=torch.long)
        table[out_of_in, offset_of_in] = torch.arange(n)
        x.cache[name] = (out_coords, out_of_in, offset_of_in, table)
    return x.cache[name]


def _gather_matmul(features, weight, table):
    """Convolution through a neighbour table: out[o] = sum_k features[table[o, k]] @ weight[k].

    ``weight`` is (K, C_in, C_out); a table entry equal to len(features) means no voxel there.
    Two exact ways, picked by how full the table is: a full table gathers an (m, K * C_in)
    matrix and applies every offset's weights in one matmul; a sparse one (a surface seen by one
    camera fills a few of the 27 offsets) gathers, multiplies and scatter-adds offset by offset,
    only the pairs that exist. Autograd differentiates either as written.
    """
    n, m, k = len(features), table.shape[0], table.shape[1]
    present = table < n
    if present.sum() > 0.3 * table.numel():
        padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])
        columns = padded.index_select(0, table.reshape(-1)).reshape(m, -1)
        return columns @ weight.reshape(-1, weight.shape[2])
    out = features.new_zeros((m, weight.shape[2]))
    for offset in range(k):
        rows = torch.nonzero(present[:, offset]).squeeze(1)
        if rows.numel():
            inputs = features.index_select(0, table.index_select(0, rows)[:, offset])
            out = out.index_add(0, rows, inputs @ weight[offset])
    return out


def _scatter_matmul(features, weight, out_of_in, offset_of_in, n_out):
    """A strided convolution input by input: out[o] += features[i] @ weight[offset of i].

    Each fine voxel feeds exactly one coarse voxel, so this is one batched product and one
    scatter-add; it suits a first layer with few channels and many kernel offsets.
    """
    per_input = torch.bmm(features[:, None, :], weight.index_select(0, offset_of_in))[:, 0]
    return features.new_zeros((n_out, weight.shape[2])).index_add(0, out_of_in, per_input)


class _SparseConv(nn.Module):
    kernel = 3

    def __init__(self, in_channels, out_channels, bias=True):
        super().__init__()
        k = self.kernel
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(out_channels, k, k, k, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        bound = 1.0 / math.sqrt(in_channels * k ** 3)
        nn.init.uniform_(self.weight, -math.sqrt(6.0) * bound, math.sqrt(6.0) * bound)

    def _matrices(self):
        """(K, C_in, C_out) weight matrices in the kernel's offset order (x slowest, z fastest).

        Without autograd (inference), the rearranged copy is kept until the weights change.
        """
        if torch.is_grad_enabled():
            return self.weight.permute(1, 2, 3, 4, 0).reshape(-1, self.in_channels, self.out_channels)
        key = (self.weight._version, self.weight.data_ptr())
        if getattr(self, "_cached_key", None) != key:
            self._cached = self.weight.detach().permute(1, 2, 3, 4, 0).reshape(
                -1, self.in_channels, self.out_channels).contiguous()
            self._cached_key = key
        return self._cached

    def extra_repr(self):
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel}"


class SubMConv3d(_SparseConv):
    """Submanifold convolution, kernel 3, stride 1, padding 1: outputs at the input's voxels."""

    kernel = 3

    def forward(self, x):
        out = _gather_matmul(x.features, self._matrices(), _submanifold_rulebook(x))
        if self.bias is not None:
            out = out + self.bias
        return x.replace(out)


class SparseConv3d(_SparseConv):
    """Strided sparse convolution, kernel k, stride k: the grid becomes k times coarser."""

    def __init__(self, in_channels, out_channels, kernel_size=2, bias=True):
        self.kernel = int(kernel_size)
        super().__init__(in_channels, out_channels, bias)

    def forward(self, x):
        out_coords, out_of_in, offset_of_in, table = _downsample_rulebook(x, self.kernel)
        if self.in_channels * self.out_channels <= 256:
            out = _scatter_matmul(x.features, self._matrices(), out_of_in, offset_of_in,
                                  len(out_coords))
        else:
            out = _gather_matmul(x.features, self._matrices(), table)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, out_coords, x.batch_size)


class SparseMaxPool3d(nn.Module):
    """Max pooling, kernel k, stride k, over the active voxels only."""

    def __init__(self, kernel_size=2):
        super().__init__()
        self.kernel = int(kernel_size)

    def forward(self, x):
        out_coords, out_of_in, _, _ = _downsample_rulebook(x, self.kernel)
        index = out_of_in[:, None].expand_as(x.features)
        out = x.features.new_full((len(out_coords), x.features.shape[1]), -torch.inf)
        out = out.scatter_reduce(0, index, x.features, reduce="amax", include_self=True)
        return SparseTensor(out, out_coords, x.batch_size)


class SparseReLU(nn.Module):
    def forward(self, x):
        return x.replace(torch.relu(x.features))


class SparseBatchNorm(nn.BatchNorm1d):
    """Batch normalisation over the active voxels' features."""

    def forward(self, x):
        return x.replace(super().forward(x.features))
