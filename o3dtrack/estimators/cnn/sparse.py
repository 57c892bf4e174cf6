"""Sparse 3D convolution written with plain PyTorch ops (trains and runs on a CPU-only wheel).

A sparse tensor is a set of active voxels: integer coordinates ``(n, 4)`` = (batch, x, y, z) and
features ``(n, C)``. A convolution builds a *rulebook* -- for every output voxel and kernel
offset, the input voxel it reads -- from the coordinates, in NumPy (integer work that needs no
gradient; a NumPy call costs a fraction of a torch call on a few thousand voxels): neighbours
through a dense window over the voxels, or sorted int64 keys and ``searchsorted``. It then gathers
the inputs and applies the offsets' weights by matmul. Autograd differentiates gather, matmul and
``index_add`` as they are, so no custom backward is needed.

Weights have spconv's layout, ``(C_out, kx, ky, kz, C_in)``, so the same tensors load into
spconv's layers (``o3dtrack.estimators.cnn.network`` does it for the optional spconv backend).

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
import threading
from dataclasses import dataclass, field

import numpy as np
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
    """int64 hash keys of (n, 4) voxel coordinates (batch, x, y, z), an array: unique per voxel,
    in the coordinates' lexicographic order.

    Each spatial axis is stored plus one, so a neighbour's key is the key plus a constant (no
    borrow between the fields for offsets of -1).
    """
    c = np.asarray(coords, np.int64)
    return ((c[:, 0] << _BITS | (c[:, 1] + 1)) << _BITS | (c[:, 2] + 1)) << _BITS | (c[:, 3] + 1)


_OFFSETS3 = np.array(list(itertools.product((-1, 0, 1), repeat=3)))  # x slowest, z fastest
_OFFSET_KEYS3 = (_OFFSETS3[:, 0] << 2 * _BITS) + (_OFFSETS3[:, 1] << _BITS) + _OFFSETS3[:, 2]

_WINDOW_CELLS = 1 << 25  # largest lookup window (int32 cells: 128 MB) before sorting instead
_scratch = threading.local()


def _window(cells):
    """A reusable int32 buffer of at least ``cells`` zeros, one per thread (int32 halves the
    memory its scattered reads touch).

    Whoever writes into it sets back to zero what it wrote before it returns.
    """
    buffer = getattr(_scratch, "window", None)
    if buffer is None or len(buffer) < cells:
        buffer = _scratch.window = np.zeros(max(cells, 1 << 20), dtype=np.int32)
    return buffer


def _columns(coords):
    """(4, n) int64 rows batch, x, y, z of (n, 4) coordinates: NumPy works row by row many times
    faster than across the four columns of an (n, 4) array."""
    return np.ascontiguousarray(np.asarray(coords, dtype=np.int64).T)


def _flat_index(rows, low, dims):
    """Each voxel's cell in a dense box of ``dims`` cells from ``low`` (batch slowest)."""
    flat = rows[0] - low[0]
    for axis in (1, 2, 3):
        flat *= dims[axis]
        flat += rows[axis] - low[axis]
    return flat


def _submanifold_rulebook(x):
    """Neighbour table (n, 27): index of the voxel at each kernel offset, or n where there is none.

    Every voxel's index is written into a dense window over the voxels' bounding box (padded by
    one cell, batch as the slowest axis), and each neighbour is read at a constant offset in that
    window: n x 27 reads, no search. The window is a zeroed buffer kept between calls (and zeroed
    again where it was written), so it costs no allocation. A huge box (scattered clutter) falls
    back to hashing: sorted keys and ``searchsorted``.
    """
    if "subm3" not in x.cache:
        rows = _columns(x.coords.numpy())
        n = rows.shape[1]
        if n == 0:
            x.cache["subm3"] = torch.zeros((0, 27), dtype=torch.long)
            return x.cache["subm3"]
        low = rows.min(axis=1) - [0, 1, 1, 1]  # one cell of padding (not along the batch)
        dims = rows.max(axis=1) + [1, 2, 2, 2] - low
        cells = int(np.prod(dims))
        if cells > _WINDOW_CELLS:
            x.cache["subm3"] = _hashed_neighbours(x)
            return x.cache["subm3"]
        flat = _flat_index(rows, low, dims)
        shift = (_OFFSETS3[:, 0] * dims[2] + _OFFSETS3[:, 1]) * dims[3] + _OFFSETS3[:, 2]
        window = _window(cells)
        # voxel i is stored as i - n, so an empty cell (0) reads as n, "none", with no test
        window[flat] = np.arange(-n, 0)
        try:
            table = window[flat[:, None] + shift]
        finally:
            window[flat] = 0
        x.cache["subm3"] = torch.from_numpy(table + np.int64(n))
    return x.cache["subm3"]


def _hashed_neighbours(x):
    """The neighbour table of _submanifold_rulebook by hashing (any extent, slower)."""
    n = len(x.coords)
    keys = keys_from_coords(x.coords.numpy())
    order = np.argsort(keys)
    sorted_keys = keys[order]
    queries = keys[:, None] + _OFFSET_KEYS3[None]
    pos = np.minimum(np.searchsorted(sorted_keys, queries), n - 1)
    return torch.from_numpy(np.where(sorted_keys[pos] == queries, order[pos], n))


def _unique_rows(keys):
    """(first, inverse) of int64 keys, as np.unique's return_index and return_inverse give them
    (distinct keys in ascending order), without its overhead on small arrays."""
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    new = np.empty(len(keys), dtype=bool)
    new[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=new[1:])
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


def _unique_voxels(rows):
    """(first, inverse) of voxels given as (4, n) rows: one voxel of each distinct coordinate
    (the last one listed), in the order those come, and each voxel's place among them.

    Through the zeroed window of :func:`_window` (each voxel's cell ends up holding the last
    voxel written to it): no sort. A huge box falls back to sorting the keys.
    """
    n = rows.shape[1]
    low = rows.min(axis=1)
    dims = rows.max(axis=1) + 1 - low
    cells = int(np.prod(dims))
    if cells > _WINDOW_CELLS:
        return _unique_rows(keys_from_coords(rows.T))
    flat = _flat_index(rows, low, dims)
    window = _window(cells)
    window[flat] = np.arange(1, n + 1)
    try:
        kept = window[flat] - 1  # the voxel each voxel's cell kept
    finally:
        window[flat] = 0
    is_kept = kept == np.arange(n)
    return np.flatnonzero(is_kept), (np.cumsum(is_kept) - 1)[kept]


class _Downsampled:
    """The rulebook of a k x k x k footprint with stride k.

    Attributes
    ----------
    out_coords : Tensor (m, 4)
        The coarse voxels, in the order of the last fine voxel each one holds.
    out_of_in : Tensor (n,)
        Each fine voxel's coarse voxel.
    offset_of_in : Tensor (n,)
        Each fine voxel's cell in the footprint (x slowest, as in the weights).
    table : Tensor (m, k**3)
        The fine voxel at each cell of each footprint, or n where there is none (made when first
        asked for: the scatter path and pooling do not need it).
    """

    def __init__(self, coords, k):
        fine = _columns(coords.numpy())
        coarse = fine.copy()
        if k & (k - 1) == 0:  # a power of two: shifts and masks (coordinates are not negative)
            coarse[1:] >>= k.bit_length() - 1
            corner = fine[1:] & (k - 1)
        else:
            coarse[1:] //= k
            corner = fine[1:] - k * coarse[1:]
        first, inverse = _unique_voxels(coarse)
        self.k, self.n = k, fine.shape[1]
        self.out_coords = torch.from_numpy(np.ascontiguousarray(coarse[:, first].T))
        self.out_of_in = torch.from_numpy(inverse)
        self.offset_of_in = torch.from_numpy((corner[0] * k + corner[1]) * k + corner[2])
        self._table = None

    @property
    def table(self):
        if self._table is None:
            table = np.full((len(self.out_coords), self.k ** 3), self.n, dtype=np.int64)
            table[self.out_of_in.numpy(), self.offset_of_in.numpy()] = np.arange(self.n)
            self._table = torch.from_numpy(table)
        return self._table


def _downsample_rulebook(x, k):
    """The :class:`_Downsampled` rulebook of a footprint of k voxels, cached on ``x``."""
    name = f"down{k}"
    if name not in x.cache:
        x.cache[name] = _Downsampled(x.coords, k)
    return x.cache[name]


def _gather_matmul(features, weight, table):
    """Convolution through a neighbour table: out[o] = sum_k features[table[o, k]] @ weight[k].

    ``weight`` is (K, C_in, C_out); a table entry equal to len(features) means no voxel there.
    Two exact ways: a full table, and any table in inference (one large operation beats many
    small ones there), gathers an (m, K * C_in) matrix and applies every offset's weights in one
    matmul; a sparse one in training (a surface seen by one camera fills a few of the 27 offsets)
    gathers, multiplies and scatter-adds offset by offset, only the pairs that exist, which keeps
    the backward small. Autograd differentiates either as written.
    """
    n, m, k = len(features), table.shape[0], table.shape[1]
    present = table < n if torch.is_grad_enabled() else None
    if present is None or present.sum() > 0.3 * table.numel():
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

    Each fine voxel feeds exactly one coarse voxel, so this is one product per voxel and one
    scatter-add; it suits a first layer with few channels and many kernel offsets. The products
    are summed input channel by input channel (a batch of tiny matmuls, or a reduction over the
    channel axis, costs two to four times as much).
    """
    chosen = weight.index_select(0, offset_of_in)  # (n, C_in, C_out)
    per_input = chosen[:, 0] * features[:, :1]
    for c in range(1, features.shape[1]):
        per_input = torch.addcmul(per_input, chosen[:, c], features[:, c:c + 1])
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
        book = _downsample_rulebook(x, self.kernel)
        if self.in_channels * self.out_channels <= 256:
            out = _scatter_matmul(x.features, self._matrices(), book.out_of_in, book.offset_of_in,
                                  len(book.out_coords))
        else:
            out = _gather_matmul(x.features, self._matrices(), book.table)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, book.out_coords, x.batch_size)


class SparseMaxPool3d(nn.Module):
    """Max pooling, kernel k, stride k, over the active voxels only."""

    def __init__(self, kernel_size=2):
        super().__init__()
        self.kernel = int(kernel_size)

    def forward(self, x):
        book = _downsample_rulebook(x, self.kernel)
        index = book.out_of_in[:, None].expand_as(x.features)
        out = x.features.new_full((len(book.out_coords), x.features.shape[1]), -torch.inf)
        out = out.scatter_reduce(0, index, x.features, reduce="amax", include_self=True)
        return SparseTensor(out, book.out_coords, x.batch_size)


class SparseReLU(nn.Module):
    def forward(self, x):
        return x.replace(torch.relu(x.features))


class SparseBatchNorm(nn.BatchNorm1d):
    """Batch normalisation over the active voxels' features."""

    def forward(self, x):
        return x.replace(super().forward(x.features))
