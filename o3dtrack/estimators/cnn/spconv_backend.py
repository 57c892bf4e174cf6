"""The optional spconv backend (extra ``spconv``): the same network and weights on spconv's layers.

spconv's sparse convolutions take weights in the layout o3dtrack's own layers use,
``(C_out, kx, ky, kz, C_in)``, and give the same outputs (the tests compare them), so a trained
ArmNet runs on either. spconv's CPU build is for inference only here: its backward needs CUDA.
"""

from __future__ import annotations

import warnings

import torch

from o3dtrack.errors import O3dTrackError
from o3dtrack.estimators.cnn.network import _COARSEST
from o3dtrack.estimators.cnn.sparse import SparseConv3d, SparseMaxPool3d, SparseReLU, SubMConv3d


def _spconv():
    try:
        import spconv.pytorch as spconv
    except ImportError:
        raise O3dTrackError("the spconv backend needs spconv: pip install 'o3dtrack[spconv]'") from None
    return spconv


class _Bias(torch.nn.Module):
    """A convolution's bias, added to the features after it (spconv's CPU kernels refuse a fused
    bias)."""

    def __init__(self, bias):
        super().__init__()
        self.bias = torch.nn.Parameter(bias.detach().clone())

    def forward(self, features):
        return features + self.bias


class SpconvArmNet(torch.nn.Module):
    """An ArmNet's stages rebuilt from spconv layers, sharing the ArmNet's weights and head."""

    def __init__(self, net):
        super().__init__()
        spconv = _spconv()
        layers, level = [], 0
        for layer in net.stages:
            if isinstance(layer, SubMConv3d):
                new = spconv.SubMConv3d(layer.in_channels, layer.out_channels, 3, padding=1,
                                        bias=False, indice_key=f"subm{level}")
            elif isinstance(layer, SparseConv3d):
                k = layer.kernel
                new = spconv.SparseConv3d(layer.in_channels, layer.out_channels, k, k, bias=False)
                level += 1
            elif isinstance(layer, SparseMaxPool3d):
                new = spconv.SparseMaxPool3d(layer.kernel, layer.kernel)
                level += 1
            elif isinstance(layer, SparseReLU):
                new = torch.nn.ReLU()
            else:
                raise TypeError(f"no spconv counterpart for {type(layer).__name__}")
            layers.append(new)
            if isinstance(layer, (SubMConv3d, SparseConv3d)):
                with torch.no_grad():
                    new.weight.copy_(layer.weight)
                if layer.bias is not None:
                    layers.append(_Bias(layer.bias))
        self.stages = spconv.SparseSequential(*layers)
        self.head = net.head
        self.dense_shape = net.dense_shape
        self._spconv = spconv

    def forward(self, x):
        """Outputs (batch, 3) of an o3dtrack SparseTensor (the same input as ArmNet's)."""
        # the grid padded to whole 64-voxel cells, so that every stride divides it as ArmNet's do
        shape = [n * _COARSEST for n in self.dense_shape]
        st = self._spconv.SparseConvTensor(x.features, x.coords.int(), shape, x.batch_size)
        with warnings.catch_warnings():  # spconv's CPU path warns about its own tensor use
            warnings.simplefilter("ignore", UserWarning)
            return self.head(self.stages(st).dense())
