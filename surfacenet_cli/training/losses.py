"""SurfaceNet losses: the supervised map loss and the adversarial objectives.

Paper (Sec. 3.3): ``L = L_sup + α·L_adv`` with

    L_sup = Σ_maps [ L1(map) + β·(1 − MS-SSIM(map)) ],   β = 0.84, α = 0.2

(the authors' code uses α = 0.015; pass ``alpha=`` to change it). Every map is compared in its
[0, 1] encoding — diffuse, roughness, specular as they are, normals as ``(n + 1) / 2`` — so that
the four terms share one scale and MS-SSIM's ``data_range`` is 1. MS-SSIM is pytorch-msssim's
definition, computed per channel (the window runs over each channel separately; a map's channels
are then averaged) by :func:`ms_ssim_per_channel`, whose hand-written backward makes forward +
backward ~3x cheaper on CPU than autograd through pytorch-msssim (``benchmarks/bench_losses.py``);
the same values to float32 rounding.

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
# SSIM's stabilising constants (K1 = 0.01, K2 = 0.03) for data range 1.
_C1 = 0.01**2
_C2 = 0.03**2
_CL = torch.channels_last


def _scales(side: int) -> tuple[int, int]:
    """(number of scales, window size) for a crop whose smaller side is ``side``."""
    levels = len(MS_SSIM_WEIGHTS)
    while levels > 1 and side // 2 ** (levels - 1) < _WINDOW:
        levels -= 1
    window = _WINDOW if side >= _WINDOW else max(1, side - (1 - side % 2))
    return levels, window


def _gaussian(size: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(size,)`` normalised Gaussian, σ = 1.5, built in float32 like pytorch-msssim's window."""
    coords = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(coords**2) / (2 * _SIGMA**2))
    return (g / g.sum()).to(device=device, dtype=dtype)


def _pool_padding(t: torch.Tensor) -> list[int]:
    """MS-SSIM's downsampling pads odd sides by one (pytorch-msssim, ``count_include_pad``)."""
    return [s % 2 for s in t.shape[2:]]


def _add_pool_adjoint(out: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``out += Pᵀ grad`` in place, ``P`` the 2x2 average pooling with :func:`_pool_padding`.

    ``out`` ``(1, K, h, w)`` and ``grad`` ``(1, K, ⌈h/2⌉, ⌈w/2⌉)``, both channels-last: every pixel
    gets ``grad / 4`` of the pooled pixel it fell in (padding counted in the divisor, as in the
    forward). Even sides: one broadcasting in-place add, where ``avg_pool2d_backward`` would
    allocate, zero-fill and scatter.
    """
    _, k, h, w = out.shape
    _, _, hp, wp = grad.shape
    src = grad.permute(0, 2, 3, 1)[:, :, None, :, None]  # (1, hp, 1, wp, 1, K)
    if h % 2 == 0 and w % 2 == 0:
        out.permute(0, 2, 3, 1).view(1, hp, 2, wp, 2, k).add_(src, alpha=0.25)
        return out
    full = torch.empty((1, k, 2 * hp, 2 * wp), dtype=out.dtype, device=out.device, memory_format=_CL)
    torch.mul(src.expand(1, hp, 2, wp, 2, k), 0.25, out=full.permute(0, 2, 3, 1).view(1, hp, 2, wp, 2, k))
    top, left = h % 2, w % 2
    return out.add_(full[:, :, top:top + h, left:left + w])


def _blur(t: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable 'valid' correlation of every channel with ``g``: ``(1, K, h, w)`` channels-last
    -> ``(1, K, h - n + 1, w - n + 1)`` channels-last, ``n = len(g)``.

    Channels-last because oneDNN's depthwise kernel vectorises over channels there: measured
    about 2.2x faster than the same grouped convolution on contiguous tensors, and 'valid'
    because its padded variant is about 2x slower again (the adjoint pads by hand instead).
    One statistic per call, not a stack of them: tensors over ~30 MB come from fresh pages
    every call (glibc's mmap threshold), and the page faults made stacked calls ~2x slower.
    """
    k, n = t.shape[1], g.numel()
    w = g.view(1, 1, 1, n).expand(k, 1, 1, n)
    return F.conv2d(F.conv2d(t, w, groups=k), w.transpose(2, 3), groups=k)


def _padded(shape: Sequence[int], border: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A channels-last ``(1, K, h + 2·border, w + 2·border)`` buffer with zero borders, and its
    ``(1, K, h, w)`` interior (to be written): a 'valid' correlation of the buffer with the
    flipped window is then the adjoint of :func:`_blur`."""
    _, k, h, w = shape
    buf = torch.empty((1, k, h + 2 * border, w + 2 * border), dtype=like.dtype, device=like.device,
                      memory_format=_CL)
    if border:
        for edge in (buf[:, :, :border], buf[:, :, -border:], buf[:, :, :, :border], buf[:, :, :, -border:]):
            edge.zero_()
    return buf, buf[:, :, border:border + h, border:border + w]


class _MSSSIMLevels(torch.autograd.Function):
    """Per-level SSIM terms of MS-SSIM with an analytic backward.

    Forward: ``x, y`` ``(B, C, H, W)``, window ``g`` ``(n,)``, ``levels`` -> ``(levels, B·C)``:
    the mean contrast-structure term ``cs`` at every level but the last and the mean SSIM
    ``l·cs`` at the last; the images are average-pooled by 2 between levels.

    With ``G`` the separable Gaussian ('valid'), ``μ = G∗x``, ``ν = G∗y``,
    ``A = G∗(x² + y² + C2)`` and ``Q = G∗(2xy + C2)`` (the constants ride along through the
    filter, whose weights sum to 1), ``cs = (Q − 2μν) / (A − μ² − ν²)`` and
    ``l = (2μν + C1) / (μ² + ν² + C1)``. SSIM uses σx² + σy², never either alone, so four
    filtered statistics suffice, and the gradient of a level's mean ``m̄ = mean(m)`` is

        ∂m̄/∂x = Gᵀ∗(∂m/∂μ) + 2x·Gᵀ∗(∂m/∂A) + 2y·Gᵀ∗(∂m/∂Q)    (y: swap x↔y, μ↔ν)

    (``/N`` pixels folded in): the backward filters three maps (four when ``y`` needs a
    gradient too) once with the adjoint ``Gᵀ``, instead of autograd's grouped-convolution
    backward through every statistic and ~20 elementwise backward nodes per level. All images
    are ``(1, B·C, h, w)`` channels-last (see :func:`_blur`).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, y: torch.Tensor, g: torch.Tensor, levels: int) -> torch.Tensor:
        b, c, h, w = x.shape
        p = b * c
        imgs = [t.reshape(1, p, h, w).contiguous(memory_format=_CL) for t in (x, y)]
        c1, c2 = (torch.tensor(v, dtype=x.dtype, device=x.device) for v in (_C1, _C2))
        values = x.new_empty((levels, p))
        saved: list[torch.Tensor] = []
        for level in range(levels):
            xl, yl = imgs
            mx, my = _blur(xl, g), _blur(yl, g)
            # Each pair of quantities below comes from the same sequence of operations with the
            # operands swapped (x·x + y·y vs x·y + y·x, ...), so that x == y gives bitwise equal
            # numerator and denominator: cs = l = 1 exactly, as in pytorch-msssim.
            den = _blur(torch.addcmul(c2, xl, xl).addcmul_(yl, yl), g)
            den.addcmul_(mx, mx, value=-1).addcmul_(my, my, value=-1)
            cs = _blur(torch.addcmul(c2, xl, yl).addcmul_(yl, xl), g)
            cs.addcmul_(mx, my, value=-1).addcmul_(my, mx, value=-1).div_(den)
            saved += [xl, yl, mx, my, cs, den]
            if level < levels - 1:
                values[level] = cs.mean((2, 3)).view(p)
                imgs = [F.avg_pool2d(t, kernel_size=2, padding=_pool_padding(t)) for t in imgs]
            else:
                lum_den = torch.addcmul(c1, mx, mx).addcmul_(my, my)
                lum = torch.addcmul(c1, mx, my).addcmul_(my, mx).div_(lum_den)
                values[level] = torch.mul(lum, cs).mean((2, 3)).view(p)
                saved += [lum, lum_den]
        ctx.save_for_backward(g, *saved)
        ctx.levels, ctx.shape = levels, (b, c, h, w)
        return values

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None, None]:
        g, *saved = ctx.saved_tensors
        b, c, h, w = ctx.shape
        p, border, flipped = b * c, g.numel() - 1, g.flip(0)
        want = [i for i in (0, 1) if ctx.needs_input_grad[i]]  # 0: x, 1: y
        if not want:
            return None, None, None, None
        lum, lum_den = saved[-2:]
        upstream: dict[int, torch.Tensor] = {}  # gradient w.r.t. x / y at the next coarser level
        for level in reversed(range(ctx.levels)):
            xl, yl, mx, my, cs, den = saved[6 * level:6 * level + 6]
            imgs, mus = (xl, yl), (mx, my)
            last = level == ctx.levels - 1
            # 2·dL/d(level mean)/N: the factor 2 of ∂A/∂x and ∂Q/∂x, and the mean, folded in here.
            scale = (grad[level] * (2 / (cs.shape[2] * cs.shape[3]))).view(1, p, 1, 1)
            buf_q, d_q = _padded(cs.shape, border, cs)
            buf_a, d_a = _padded(cs.shape, border, cs)
            torch.div(scale * lum if last else scale, den, out=d_q)    # 2·∂m/∂Q
            torch.mul(cs, d_q, out=d_a)                                 # −2·∂m/∂A
            if last:
                lum_part = torch.div(cs, lum_den).mul_(scale)
            g_q, g_a = _blur(buf_q, flipped), _blur(buf_a, flipped)
            del buf_q, buf_a
            for i in want:
                buf_m, d_m = _padded(cs.shape, border, cs)               # ∂m/∂μ (x) or ∂m/∂ν (y)
                torch.mul(mus[i], d_a, out=d_m).addcmul_(mus[1 - i], d_q, value=-1)
                if last:  # + cs·∂l/∂μ = 2·cs·(ν − μ·l) / (μ² + ν² + C1)
                    d_m.addcmul_(torch.addcmul(mus[1 - i], mus[i], lum, value=-1), lum_part)
                out = _blur(buf_m, flipped)
                del buf_m
                if i in upstream:
                    _add_pool_adjoint(out, upstream[i])
                upstream[i] = out.addcmul_(imgs[i], g_a, value=-1).addcmul_(imgs[1 - i], g_q)
        # Back to the caller's layout in a plain copy (an elementwise op writing the transposed
        # layout directly was measured 4x slower than this copy).
        return tuple(upstream[i].reshape(b, c, h, w).contiguous() if i in upstream else None
                     for i in (0, 1)) + (None, None)


def ms_ssim_per_channel(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """MS-SSIM of every channel of ``x`` vs ``y`` (images in [0, 1]).

    Shape: ``(B, C, H, W)`` twice -> ``(B, C)``.

    pytorch-msssim's definition (Gaussian window σ = 1.5, K = (0.01, 0.03), 'valid' filtering,
    average pooling by 2 between scales, ``Π_j cs_j^{w_j} · ssim_M^{w_M}`` with negative terms
    clipped to 0), computed by :class:`_MSSSIMLevels` with an analytic backward, all channels in
    one pass. 5 scales with an 11-tap window when the smaller side is at least 176 px (equal to
    ``pytorch_msssim.ms_ssim`` there, to float32 rounding); smaller crops keep the window and
    drop the coarsest scales (weights renormalised), and crops under 11 px use one scale with a
    window of the crop size.
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"expected two equal (B, C, H, W) shapes, got {tuple(x.shape)} and {tuple(y.shape)}")
    levels, window = _scales(min(x.shape[-2:]))
    weights = torch.tensor(MS_SSIM_WEIGHTS[:levels], dtype=x.dtype, device=x.device)
    if levels < len(MS_SSIM_WEIGHTS):
        weights = weights / weights.sum()
    g = _gaussian(window, x.dtype, x.device)
    with _fp32(x.device):  # in the inputs' dtype throughout: the in-place steps need one dtype
        terms = torch.relu(_MSSSIMLevels.apply(x, y, g, levels))
    return torch.prod(terms ** weights.view(-1, 1), dim=0).view(x.shape[:2])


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
        # One MS-SSIM pass over all 10 channels (per channel), averaged per map below: the same
        # as one call per map, several times faster on CPU.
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
        :class:`~surfacenet_cli.rendering.render.Scene` of batch B.
    Returns:
        float32 scalar (gradient reaches ``pred`` only).
    """
    from ..rendering.render import render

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
