"""The sparse layers against torch's dense Conv3d / MaxPool3d on the same input: forward and gradients."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from o3dtrack.estimators.cnn.sparse import SparseConv3d, SparseMaxPool3d, SparseTensor, SubMConv3d  # noqa: E402

SHAPE = (12, 8, 16)  # multiples of 4, so the dense stride-2 layers cover every voxel


def _random_sparse(rng, batch=2, n=60, channels=3):
    coords = []
    for b in range(batch):
        flat = rng.choice(np.prod(SHAPE), n, replace=False)
        xyz = np.stack(np.unravel_index(flat, SHAPE), axis=1)
        coords.append(np.concatenate([np.full((n, 1), b), xyz], axis=1))
    coords = torch.from_numpy(np.concatenate(coords)).long()
    features = torch.from_numpy(rng.normal(size=(len(coords), channels))).requires_grad_()
    return SparseTensor(features, coords, batch)


def _dense_input(x):
    """The dense tensor of x, differentiable back to x.features."""
    return x.dense(SHAPE)


def _at(dense, coords):
    """Features (n, C) of a dense (B, C, X, Y, Z) tensor at voxel coordinates (n, 4)."""
    b, i, j, k = coords.unbind(1)
    return dense.permute(0, 2, 3, 4, 1)[b, i, j, k]


def _compare(sparse_out, dense_out, x):
    expected = _at(dense_out, sparse_out.coords)
    assert torch.allclose(sparse_out.features, expected, atol=1e-5)
    # gradients of the same scalar function of the active outputs
    g = torch.from_numpy(np.random.default_rng(1).normal(size=tuple(expected.shape)))
    (grad_sparse,) = torch.autograd.grad((sparse_out.features * g).sum(), x.features, retain_graph=True)
    (grad_dense,) = torch.autograd.grad((expected * g).sum(), x.features)
    assert torch.allclose(grad_sparse, grad_dense, atol=1e-5)
    return grad_sparse


@pytest.mark.parametrize("n", [60, 1200])  # a sparse and a nearly full grid: both code paths
def test_submanifold_conv_matches_dense_conv3d_at_active_voxels(n):
    rng = np.random.default_rng(0)
    x = _random_sparse(rng, n=n)
    conv = SubMConv3d(3, 4).double()
    dense = torch.nn.Conv3d(3, 4, 3, padding=1).double()
    with torch.no_grad():
        dense.weight.copy_(conv.weight.permute(0, 4, 1, 2, 3))
        conv.bias.copy_(torch.arange(4.0))
        dense.bias.copy_(conv.bias)
    y = conv(x)
    assert torch.equal(y.coords, x.coords)
    _compare(y, dense(_dense_input(x)), x)
    (gw_sparse,) = torch.autograd.grad(conv(x).features.sum(), conv.weight)
    (gw_dense,) = torch.autograd.grad(_at(dense(_dense_input(x)), x.coords).sum(), dense.weight)
    assert torch.allclose(gw_sparse.permute(0, 4, 1, 2, 3), gw_dense, atol=1e-5)


@pytest.mark.parametrize("k, channels", [(2, 5), (4, 5), (2, 120)])  # scatter and gather paths
def test_strided_conv_matches_dense_conv3d(k, channels):
    rng = np.random.default_rng(2)
    x = _random_sparse(rng, n=150)
    conv = SparseConv3d(3, channels, kernel_size=k).double()
    dense = torch.nn.Conv3d(3, channels, k, stride=k).double()
    with torch.no_grad():
        dense.weight.copy_(conv.weight.permute(0, 4, 1, 2, 3))
        dense.bias.copy_(conv.bias)
    y = conv(x)
    # the active outputs are exactly the coarse voxels that hold an active input, each once
    coarse = torch.unique(torch.cat([x.coords[:, :1], x.coords[:, 1:] // k], 1), dim=0)
    assert torch.equal(torch.unique(y.coords, dim=0), coarse) and len(y.coords) == len(coarse)
    _compare(y, dense(_dense_input(x)), x)
    (gw_sparse,) = torch.autograd.grad(conv(x).features.sum(), conv.weight)
    (gw_dense,) = torch.autograd.grad(_at(dense(_dense_input(x)), y.coords).sum(), dense.weight)
    assert torch.allclose(gw_sparse.permute(0, 4, 1, 2, 3), gw_dense, atol=1e-5)


def test_max_pool_matches_dense_max_pool_over_active_voxels():
    rng = np.random.default_rng(3)
    x = _random_sparse(rng)
    y = SparseMaxPool3d()(x)
    # inactive voxels must not win the maximum: fill them with -inf in the dense input
    active = x.replace(torch.ones_like(x.features)).dense(SHAPE) > 0
    dense_in = torch.where(active, x.dense(SHAPE), torch.tensor(-torch.inf, dtype=torch.float64))
    pooled = torch.nn.functional.max_pool3d(dense_in, 2, 2)
    _compare(y, pooled, x)


def test_hashed_and_windowed_neighbour_tables_agree():
    """The window is a buffer kept between calls: what earlier tensors left in it must not count."""
    from o3dtrack.estimators.cnn import sparse

    for seed, batch, n in [(4, 3, 200), (7, 1, 900), (8, 2, 40)]:
        x = _random_sparse(np.random.default_rng(seed), batch=batch, n=n)
        windowed = sparse._submanifold_rulebook(x)
        assert torch.equal(windowed, sparse._hashed_neighbours(x))
        # the centre offset of every voxel is the voxel itself
        assert torch.equal(windowed[:, 13], torch.arange(len(x.coords)))


def test_downsampling_through_the_window_and_by_sorting_agree(monkeypatch):
    """A huge box falls back to sorted keys: the same coarse voxels, inputs and footprint cells."""
    from o3dtrack.estimators.cnn import sparse

    x = _random_sparse(np.random.default_rng(9), batch=3, n=300)
    windowed = sparse._Downsampled(x.coords, 2)
    monkeypatch.setattr(sparse, "_WINDOW_CELLS", 0)
    ordered = sparse._Downsampled(x.coords, 2)
    assert torch.equal(ordered.offset_of_in, windowed.offset_of_in)
    # the same coarse voxel for every input, whatever order each lists them in
    assert torch.equal(ordered.out_coords[ordered.out_of_in], windowed.out_coords[windowed.out_of_in])
    assert len(ordered.out_coords) == len(windowed.out_coords)


def test_a_sample_gives_the_same_output_in_any_batch():
    """Each sample's voxels are keyed with its batch index: large batches must not mix them."""
    rng = np.random.default_rng(5)
    x = _random_sparse(rng, batch=40, n=80)
    layers = torch.nn.Sequential(SparseConv3d(3, 4, kernel_size=4), SubMConv3d(4, 4),
                                 SparseMaxPool3d()).double()
    together = layers(x)
    for b in (0, 17, 39):
        pick = x.coords[:, 0] == b
        coords = x.coords[pick].clone()
        coords[:, 0] = 0
        alone = layers(SparseTensor(x.features[pick], coords, 1))
        mine = together.coords[:, 0] == b
        assert torch.equal(together.coords[mine][:, 1:], alone.coords[:, 1:])
        assert torch.allclose(together.features[mine], alone.features, atol=1e-12)


def test_spconv_backend_gives_the_same_outputs():
    pytest.importorskip("spconv.pytorch")
    from o3dtrack.estimators.cnn.network import ArmNet
    from o3dtrack.estimators.cnn.spconv_backend import SpconvArmNet

    rng = np.random.default_rng(6)
    torch.manual_seed(6)
    grid_size = (200, 130, 150)
    net = ArmNet(grid_size, (8, 16, 16, 32, 8), patch=4).eval()
    coords = []
    for b in range(3):
        centre = rng.uniform(20, 110, 3)
        xyz = np.unique((centre + rng.normal(0, 15, (400, 3))).astype(int).clip(0, 129), axis=0)
        coords.append(np.concatenate([np.full((len(xyz), 1), b), xyz], axis=1))
    coords = torch.from_numpy(np.concatenate(coords)).long()
    x = SparseTensor(torch.randn(len(coords), 4), coords, 3)
    with torch.no_grad():
        native, twin = net(x), SpconvArmNet(net)(x)
        exact = net.double()(SparseTensor(x.features.double(), x.coords, 3)).float()
    # the native layers are float32-exact; spconv's CPU kernels are 2e-5 to 1.2e-4 off
    # on outputs of about 0.05 (over torch seeds), so they are held to 5e-4
    np.testing.assert_allclose(native.numpy(), exact.numpy(), atol=1e-6)
    np.testing.assert_allclose(twin.numpy(), exact.numpy(), atol=5e-4)
