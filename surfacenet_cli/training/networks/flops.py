"""Parameter and FLOP counts of a network, with forward hooks (no extra dependency).

FLOPs are counted as 2 × multiply-accumulates of convolutions, transposed convolutions and linear
layers only; normalisation, activations, pooling and interpolation are left out (they add well
under 5 % for these networks).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["count_parameters", "count_flops"]


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (trainable or not; buffers excluded)."""
    return sum(p.numel() for p in model.parameters())


def _conv_macs(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> int:
    if isinstance(module, nn.ConvTranspose2d):
        # Each input pixel scatters a k×k×(out/groups) kernel.
        x = inputs[0]
        k = module.kernel_size[0] * module.kernel_size[1]
        return x.numel() * k * module.out_channels // module.groups
    if isinstance(module, nn.Conv2d):
        k = module.kernel_size[0] * module.kernel_size[1]
        return output.numel() * k * module.in_channels // module.groups
    if isinstance(module, nn.Linear):
        return output.numel() * module.in_features
    return 0


@torch.no_grad()
def count_flops(model: nn.Module, *inputs: torch.Tensor) -> int:
    """FLOPs (2 × MACs) of one forward of ``model(*inputs)`` in eval mode."""
    total = 0

    def hook(module: nn.Module, args: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        nonlocal total
        total += 2 * _conv_macs(module, args, output)

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear))]
    was_training = model.training
    model.eval()
    try:
        model(*inputs)
    finally:
        model.train(was_training)
        for handle in handles:
            handle.remove()
    return total
