"""SurfaceNet losses: the supervised map loss and the adversarial objectives.

Paper (Sec. 3.3): ``L = L_sup + α·L_adv`` with

    L_sup = Σ_maps [ L1(map) + β·(1 − MS-SSIM(map)) ],   β = 0.84, α = 0.2

(the authors' code uses α = 0.015; pass ``alpha=`` to change it). Every map is compared in its
[0, 1] encoding — diffuse, roughness, specular as they are, normals as ``(n + 1) / 2`` — so that
the four terms share one scale and MS-SSIM's ``data_range`` is 1. MS-SSIM comes from
``pytorch-msssim`` and is computed per map (its window runs over each channel separately; a map's
channels are then averaged).

MS-SSIM crop sizes: standard 5-scale MS-SSIM with an 11-tap Gaussian window needs a smaller side
of at least 176 px (11 px at the coarsest scale; 256² training crops satisfy it). Smaller crops
keep the window and drop the coarsest scales, renormalising the remaining weights (128 px: 4
scales, 64 px: 3, 32 px: 2, 16 px: 1); crops under 11 px use one scale with a window the size of
the crop. See :func:`ms_ssim_per_channel`.

All losses are computed in float32 with autocast disabled, whatever the caller's autocast state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from pytorch_msssim.ssim import _fspecial_gauss_1d, _ssim

from ..conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS

__all__ = [
    "ALPHA",
    "ALPHA_AUTHORS_CODE",
    "BETA",
    "AdversarialLoss",
    "ADVERSARIAL_LOSSES",
    "adversarial_loss",
    "encode_unit",
    "MS_SSIM_WEIGHTS",
    "ms_ssim_map",
    "ms_ssim_per_channel",
    "supervised_loss",
    "generator_loss",
]

ALPHA = 0.2
ALPHA_AUTHORS_CODE = 0.015
BETA = 0.84


def _fp32(device: torch.device) -> torch.autocast:
    return torch.autocast(device_type=device.type, enabled=False)


def encode_unit(maps: torch.Tensor) -> torch.Tensor:
    """``(B, 10, H, W)`` maps in the conventions -> the same in [0, 1] (normals as ``(n+1)/2``)."""
    parts = []
    for name in MAP_NAMES:
        value = maps[:, CHANNEL_SLICES[name]]
        parts.append((value + 1.0) * 0.5 if name == "normal" else value)
    return torch.cat(parts, dim=1)


#: Standard MS-SSIM scale weights (Wang et al. 2003), finest first.
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
_WINDOW = 11
_SIGMA = 1.5


def _scales(side: int) -> tuple[int, int]:
    """(number of scales, window size) for a crop whose smaller side is ``side``."""
    levels = len(MS_SSIM_WEIGHTS)
    while levels > 1 and side // 2 ** (levels - 1) < _WINDOW:
        levels -= 1
    window = _WINDOW if side >= _WINDOW else max(1, side - (1 - side % 2))
    return levels, window


def ms_ssim_per_channel(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """MS-SSIM of every channel of ``x`` vs ``y`` (images in [0, 1]).

    Shape: ``(B, C, H, W)`` twice -> ``(B, C)``.

    Uses pytorch-msssim's SSIM kernel (``_ssim``: Gaussian window σ = 1.5, K = (0.01, 0.03)) and
    its multi-scale product ``Π_j cs_j^{w_j} · ssim_M^{w_M}`` (negative terms clipped to 0), one
    grouped pass over all channels. 5 scales with an 11-tap window when the smaller side is at
    least 176 px (equal to ``pytorch_msssim.ms_ssim`` there); smaller crops keep the window and
    drop the coarsest scales (weights renormalised), and crops under 11 px use one scale with a
    window of the crop size.
    """
    levels, window = _scales(min(x.shape[-2:]))
    weights = torch.tensor(MS_SSIM_WEIGHTS[:levels], dtype=x.dtype, device=x.device)
    if levels < len(MS_SSIM_WEIGHTS):
        weights = weights / weights.sum()
    win = _fspecial_gauss_1d(window, _SIGMA).repeat(x.shape[1], 1, 1, 1)
    terms = []
    for level in range(levels):
        sim, cs = _ssim(x, y, data_range=1.0, win=win, size_average=False, K=(0.01, 0.03))
        if level < levels - 1:
            terms.append(torch.relu(cs))
            padding = [s % 2 for s in x.shape[2:]]
            x = F.avg_pool2d(x, kernel_size=2, padding=padding)
            y = F.avg_pool2d(y, kernel_size=2, padding=padding)
    terms.append(torch.relu(sim))
    return torch.prod(torch.stack(terms) ** weights.view(-1, 1, 1), dim=0)


def ms_ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """MS-SSIM of one map: ``(B, C, H, W)`` twice in [0, 1] -> scalar (mean over batch, channels)."""
    return ms_ssim_per_channel(x, y).mean()


def supervised_loss(pred: torch.Tensor, target: torch.Tensor, *, beta: float = BETA,
                    weights: Mapping[str, float] | None = None
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``Σ_maps w_map·[L1 + β·(1 − MS-SSIM)]`` on the [0, 1] encodings.

    Shape:
        pred, target: ``(B, 10, H, W)`` in the conventions (float, any dtype).
    Args:
        weights: ``{map name: w_map}``; maps left out weigh 1 (the paper: every weight 1).
    Returns:
        ``(total, parts)``: ``total`` a float32 scalar with gradient; ``parts`` maps each map name
        to its detached, unweighted term and ``l1/<map>`` / ``msssim/<map>`` to the L1 and
        MS-SSIM values.
    """
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(MAP_NAMES))
    if unknown:
        raise ValueError(f"unknown map weight(s) {', '.join(unknown)}; maps: {', '.join(MAP_NAMES)}")
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"pred and target must both be (B, {TOTAL_CHANNELS}, H, W), got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    with _fp32(pred.device):
        p = encode_unit(pred.float())
        t = encode_unit(target.float())
        # One grouped MS-SSIM pass over all 10 channels (per channel), averaged per map below:
        # the same as one call per map, several times faster on CPU.
        sims = ms_ssim_per_channel(p, t)
        total = p.new_zeros(())
        parts: dict[str, torch.Tensor] = {}
        for name in MAP_NAMES:
            sl = CHANNEL_SLICES[name]
            l1 = F.l1_loss(p[:, sl], t[:, sl])
            sim = sims[:, sl].mean()
            term = l1 + beta * (1.0 - sim)
            total = total + float(weights.get(name, 1.0)) * term
            parts[name] = term.detach()
            parts[f"l1/{name}"] = l1.detach()
            parts[f"msssim/{name}"] = sim.detach()
    return total, parts


#: Offset inside the rendering loss's log: compresses flash hot spots, keeps dark pixels finite.
RENDER_LOG_EPS = 0.01


def rendering_loss(pred: torch.Tensor, target: torch.Tensor, scenes: Sequence) -> torch.Tensor:
    """Appearance loss: mean over ``scenes`` of L1 between ``log(eps + render)`` of both materials.

    Not in the SurfaceNet paper (Deschaintre et al. 2018 train with it alone). Per-map L1 lets a
    network predict flat normals and average speculars for a long time, because their errors are
    small in the maps; under light from other directions they change the picture a lot.

    Shape:
        pred, target: ``(B, 10, H, W)`` in the conventions; each scene a
        :class:`~surfacenet_cli.training.render.Scene` of batch B.
    Returns:
        float32 scalar (gradient reaches ``pred`` only).
    """
    from .render import render

    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"pred and target must both be (B, {TOTAL_CHANNELS}, H, W), got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    if not scenes:
        raise ValueError("rendering_loss needs at least one scene")
    with _fp32(pred.device):
        terms = []
        for scene in scenes:
            rendered = render(pred.float(), scene)
            with torch.no_grad():
                truth = render(target.float(), scene)
            terms.append((torch.log(rendered + RENDER_LOG_EPS) - torch.log(truth + RENDER_LOG_EPS)).abs().mean())
        return torch.stack(terms).mean()


@dataclass(frozen=True)
class AdversarialLoss:
    """A GAN objective on discriminator logits (any shape; patch logits are averaged).

    Attributes:
        discriminator: ``(real_logits, fake_logits) -> loss`` the discriminator minimises.
        generator: ``fake_logits -> loss`` the generator minimises.
    """

    name: str
    discriminator: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    generator: Callable[[torch.Tensor], torch.Tensor]


def _bce(logits: torch.Tensor, target: float) -> torch.Tensor:
    logits = logits.float()
    return F.binary_cross_entropy_with_logits(logits, torch.full_like(logits, target))


def _standard_d(real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    with _fp32(real.device):
        return _bce(real, 1.0) + _bce(fake, 0.0)


def _standard_g(fake: torch.Tensor) -> torch.Tensor:
    # Non-saturating form: maximise log D(G(x)) rather than minimise log(1 − D(G(x))).
    with _fp32(fake.device):
        return _bce(fake, 1.0)


def _lsgan_d(real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    with _fp32(real.device):
        return ((real.float() - 1.0) ** 2).mean() + (fake.float() ** 2).mean()


def _lsgan_g(fake: torch.Tensor) -> torch.Tensor:
    with _fp32(fake.device):
        return ((fake.float() - 1.0) ** 2).mean()


#: name -> objective. ``standard``: the paper's log loss (BCE on logits); ``lsgan``: least squares
#: (Mao et al. 2017), as in the authors' code.
ADVERSARIAL_LOSSES: dict[str, AdversarialLoss] = {
    "standard": AdversarialLoss("standard", _standard_d, _standard_g),
    "lsgan": AdversarialLoss("lsgan", _lsgan_d, _lsgan_g),
}


def adversarial_loss(name: str) -> AdversarialLoss:
    """The objective called ``name``; ``ValueError`` lists the valid names."""
    try:
        return ADVERSARIAL_LOSSES[name]
    except KeyError:
        raise ValueError(f"unknown adversarial loss {name!r}; valid: {', '.join(ADVERSARIAL_LOSSES)}") from None


def generator_loss(sup: torch.Tensor, fake_logits: Sequence[torch.Tensor], *, alpha: float = ALPHA,
                   kind: str = "standard") -> tuple[torch.Tensor, torch.Tensor]:
    """``L = L_sup + α·L_adv``.

    Args:
        sup: the supervised total from :func:`supervised_loss`.
        fake_logits: discriminator logits of generated maps, one tensor per stream (synthetic
            inputs, unlabeled real photos); ``L_adv`` is their mean, so α keeps its meaning
            whether or not the real stream is used. Empty -> ``L = L_sup``.
    Returns:
        ``(L, L_adv)``, both float32 scalars (``L_adv`` zero when there are no streams).
    """
    objective = adversarial_loss(kind)
    if not fake_logits:
        return sup, sup.new_zeros(())
    adv = torch.stack([objective.generator(logits) for logits in fake_logits]).mean()
    return sup.float() + alpha * adv, adv
