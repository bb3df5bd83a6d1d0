"""BatchNorm folded into the convolution before it, for eager inference: :func:`fold_batchnorm`.

In eval mode a BatchNorm (or torchvision's ``FrozenBatchNorm2d``) is a per-channel affine map, so
``bn(conv(x))`` equals one convolution with rescaled weights and a bias. Every backbone here puts its norm
right after its convolution inside an ``nn.Sequential`` (the residual convnet, MobileNetV3, EfficientNet-Lite),
which is the only pattern folded: a norm elsewhere is left as it is.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torchvision.ops import FrozenBatchNorm2d

__all__ = ["fold_batchnorm", "fold_conv_bn"]


def fold_conv_bn(conv: nn.Conv2d, bn: nn.Module) -> nn.Conv2d:
    """A copy of ``conv`` (same class, e.g. a padding subclass) computing ``bn(conv(x))`` of an eval-mode ``bn``.

    Args:
        conv: a ``Conv2d`` (or subclass).
        bn: a ``BatchNorm2d`` or ``FrozenBatchNorm2d`` over ``conv``'s output channels.

    Raises:
        ValueError: ``bn`` is not one of those, or its channels are not ``conv``'s.
    """
    if not isinstance(bn, (nn.BatchNorm2d, FrozenBatchNorm2d)):
        raise ValueError(f"expected a BatchNorm2d or FrozenBatchNorm2d, got {type(bn).__name__}")
    if bn.running_mean.numel() != conv.out_channels:
        raise ValueError(f"norm over {bn.running_mean.numel()} channels after a conv with {conv.out_channels}")
    weight = bn.weight if bn.weight is not None else torch.ones_like(bn.running_mean)
    bias = bn.bias if bn.bias is not None else torch.zeros_like(bn.running_mean)
    with torch.no_grad():
        scale = weight / torch.sqrt(bn.running_var + bn.eps)
        fused = copy.deepcopy(conv)
        fused.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
        conv_bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        fused.bias = nn.Parameter((conv_bias - bn.running_mean) * scale + bias)
    return fused


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """A copy of ``module`` for inference with each (conv, norm) pair of an ``nn.Sequential`` folded into one conv.

    The norm's place in the ``Sequential`` becomes an ``nn.Identity``, so indices (and torchvision's
    ``IntermediateLayerGetter`` return layers) stay valid. The copy is in eval mode; ``module`` is not changed.

    Args:
        module: any module, e.g. a detector's backbone.

    Returns:
        The folded copy.
    """
    folded = copy.deepcopy(module).eval()
    for seq in folded.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        keys = list(seq._modules)
        for a, b in zip(keys, keys[1:]):
            conv, bn = seq._modules[a], seq._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, (nn.BatchNorm2d, FrozenBatchNorm2d)):
                seq._modules[a] = fold_conv_bn(conv, bn)
                seq._modules[b] = nn.Identity()
    return folded
