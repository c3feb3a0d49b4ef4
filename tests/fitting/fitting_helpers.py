"""Materials for the fitting tests, made from formulas (no data files)."""

from __future__ import annotations

import math


def bumpy_material(size: int = 48, *, seed: int = 0):
    """``(1, 10, size, size)`` maps: a two-tone albedo, sine bumps (normals from their height), roughness
    0.3-0.6 in a gradient, a dielectric F0 0.04."""
    import torch

    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    phase = 2 * math.pi * torch.rand(2, generator=g)
    freq = 2.5 * math.pi
    amp = 0.06
    # height h = amp sin(f x + p0) sin(f y + p1); normal (-dh/dx, -dh/dy, 1), y up (row 0 is +y)
    hx = amp * freq * torch.cos(freq * x + phase[0]) * torch.sin(freq * y + phase[1])
    hy = amp * freq * torch.sin(freq * x + phase[0]) * torch.cos(freq * y + phase[1])
    n = torch.stack([-hx, hy, torch.ones_like(x)])  # image rows grow downwards: y_up = -row
    n = n / n.norm(dim=0, keepdim=True)
    maps = torch.zeros(1, 10, size, size)
    two_tone = (torch.sin(3.0 * x + 1.0) * torch.cos(2.0 * y) > 0).float()
    colour_a = torch.tensor([0.55, 0.35, 0.2])
    colour_b = torch.tensor([0.2, 0.3, 0.45])
    maps[0, 0:3] = colour_a[:, None, None] * two_tone + colour_b[:, None, None] * (1 - two_tone)
    maps[0, 3:6] = n
    maps[0, 6] = 0.3 + 0.15 * (x + 1)
    maps[0, 7:10] = 0.04
    return maps
