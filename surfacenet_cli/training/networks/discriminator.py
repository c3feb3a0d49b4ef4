"""Discriminators: the paper's patch discriminator and an image-level one for the ablation.

Both read a stack of maps in the conventions (``(B, 10, H, W)``: diffuse, normal, roughness,
specular), optionally concatenated with the photo the maps were estimated from (13 channels), and
re-encode every channel onto [-1, 1] first (albedos and roughness as ``2v - 1``, normals as they
are; the photo is expected in the generator's [-1, 1] input encoding).

Patch discriminator (PatchGAN, pix2pix/authors' code with ``n_layers=4``): six 4×4 convolutions,
four with stride 2 and two with stride 1, all padding 1. For a 256² input the sizes run
256 -> 128 -> 64 -> 32 -> 16 -> 15 -> 14, i.e. 14×14 patch logits (each seeing a 94² receptive
field); the adversarial loss averages them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ...conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS

__all__ = [
    "DiscriminatorConfig",
    "DISCRIMINATORS",
    "PatchDiscriminator",
    "ImageDiscriminator",
    "build_discriminator",
    "discriminator_config",
    "encode_maps",
]

NORMS = ("batch", "instance", "none")


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Attributes:
        name: ``"patch"`` (paper) or ``"image"`` (ablation: one logit per image).
        with_image: also feed the input photo (13 input channels instead of 10).
        base: channels of the first convolution (doubling per stride-2 layer, capped at 8×).
        norm: ``"batch"`` (authors' code), ``"instance"`` or ``"none"``.
        strided: number of stride-2 convolutions (patch: 4 -> 14×14 at 256²; image: 6).
    """

    name: str = "patch"
    with_image: bool = False
    base: int = 64
    norm: str = "batch"
    strided: int = 4

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def encode_maps(maps: torch.Tensor) -> torch.Tensor:
    """``(B, 10, H, W)`` maps in the conventions -> the same on [-1, 1] (normals unchanged)."""
    parts = []
    for name in MAP_NAMES:
        value = maps[:, CHANNEL_SLICES[name]]
        parts.append(value if name == "normal" else value * 2.0 - 1.0)
    return torch.cat(parts, dim=1)


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=True)
    return nn.Identity()


def _trunk(in_ch: int, base: int, strided: int, stride_one: int, norm: str) -> tuple[nn.Sequential, int]:
    """``strided`` 4×4/2 convs then ``stride_one`` 4×4/1 convs, LeakyReLU(0.2), no norm on the first."""
    layers: list[nn.Module] = [nn.Conv2d(in_ch, base, 4, stride=2, padding=1), nn.LeakyReLU(0.2, inplace=True)]
    ch = base
    for i in range(1, strided + stride_one):
        out = base * min(2 ** i, 8)
        stride = 2 if i < strided else 1
        layers += [nn.Conv2d(ch, out, 4, stride=stride, padding=1, bias=norm != "batch"), _norm(norm, out),
                   nn.LeakyReLU(0.2, inplace=True)]
        ch = out
    return nn.Sequential(*layers), ch


class _Discriminator(nn.Module):
    def __init__(self, config: DiscriminatorConfig) -> None:
        super().__init__()
        self.config = config.to_dict()
        self.with_image = config.with_image
        self.in_channels = TOTAL_CHANNELS + (3 if config.with_image else 0)

    def _input(self, maps: torch.Tensor, image: torch.Tensor | None) -> torch.Tensor:
        if maps.ndim != 4 or maps.shape[1] != TOTAL_CHANNELS:
            raise ValueError(f"discriminator maps must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(maps.shape)}")
        x = encode_maps(maps)
        if self.with_image:
            if image is None:
                raise ValueError("this discriminator was built with with_image=True: pass the input photo")
            x = torch.cat([x, image.to(x.dtype)], dim=1)
        return x


class PatchDiscriminator(_Discriminator):
    """Six 4×4 convs -> patch logits.

    Shape:
        maps ``(B, 10, H, W)`` (+ image ``(B, 3, H, W)`` in [-1, 1] if ``with_image``) ->
        logits ``(B, 1, H/16 - 2, W/16 - 2)``: 14×14 for 256².
    """

    def __init__(self, config: DiscriminatorConfig) -> None:
        super().__init__(config)
        trunk, ch = _trunk(self.in_channels, config.base, config.strided, 1, config.norm)
        self.main = nn.Sequential(*trunk, nn.Conv2d(ch, 1, 4, stride=1, padding=1))

    def forward(self, maps: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        return self.main(self._input(maps, image))


class ImageDiscriminator(_Discriminator):
    """Strided 4×4 convs, global average pooling and a linear layer: one logit per image.

    Shape: maps ``(B, 10, H, W)`` (+ image) -> logits ``(B, 1, 1, 1)``.
    """

    def __init__(self, config: DiscriminatorConfig) -> None:
        super().__init__(config)
        self.main, ch = _trunk(self.in_channels, config.base, config.strided, 0, config.norm)
        self.classifier = nn.Linear(ch, 1)

    def forward(self, maps: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        feat = self.main(self._input(maps, image)).mean(dim=(2, 3))
        return self.classifier(feat).view(-1, 1, 1, 1)


#: name -> (class, default config).
DISCRIMINATORS: dict[str, tuple[type[_Discriminator], DiscriminatorConfig]] = {
    "patch": (PatchDiscriminator, DiscriminatorConfig(name="patch", strided=4)),
    "image": (ImageDiscriminator, DiscriminatorConfig(name="image", strided=6)),
}


def discriminator_config(config: Mapping[str, Any] | str | None = None) -> DiscriminatorConfig:
    """Resolve a name or dict (``name`` picks the preset, other keys override) into a config."""
    if config is None or isinstance(config, str):
        config = {"name": config or "patch"}
    overrides = dict(config)
    name = overrides.pop("name", "patch")
    if name not in DISCRIMINATORS:
        raise ValueError(f"unknown discriminator {name!r}; valid discriminators: {', '.join(DISCRIMINATORS)}")
    fields = {f.name for f in dataclasses.fields(DiscriminatorConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown discriminator option(s) {', '.join(unknown)}; valid: {', '.join(sorted(fields))}")
    cfg = dataclasses.replace(DISCRIMINATORS[name][1], **overrides)
    if cfg.norm not in NORMS:
        raise ValueError(f"unknown discriminator norm {cfg.norm!r}; valid: {', '.join(NORMS)}")
    return cfg


def build_discriminator(config: Mapping[str, Any] | str | None = None) -> _Discriminator:
    """Build a discriminator: ``build_discriminator({"name": "patch", "with_image": True})``."""
    cfg = discriminator_config(config)
    return DISCRIMINATORS[cfg.name][0](cfg)
