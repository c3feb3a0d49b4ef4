"""From linear radiance to a phone-like 8-bit sRGB photo (torch).

The camera model, in order: white balance and exposure gains, highlight protection (the exposure
is lowered until at most a given share of pixels would clip, as a phone's metering does), sensor
noise, clipping to the sensor's range, the sRGB transfer function (IEC 61966-2-1), optional JPEG
compression (8×8 DCT quantisation of YCbCr with 4:2:0 chroma subsampling, IJG quality scaling)
and 8-bit quantisation.

All functions take ``(B, 3, H, W)`` tensors, compute in float32 (also under bf16 autocast) and return
float32. Rounding steps (8-bit, JPEG) pass gradients straight through, so a photo stays usable in a
loss; nothing here is trained through on purpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = [
    "MAX_HIGHLIGHT_DARKENING",
    "highlight_gain",
    "linear_to_srgb",
    "srgb_to_linear",
    "jpeg_compress",
    "to_photo",
    "PhotoParams",
    "sample_photo_params",
]

# IJG / ITU-T T.81 Annex K base quantisation tables (quality 50).
_LUMA_TABLE = (
    (16, 11, 10, 16, 24, 40, 51, 61),
    (12, 12, 14, 19, 26, 58, 60, 55),
    (14, 13, 16, 24, 40, 57, 69, 56),
    (14, 17, 22, 29, 51, 87, 80, 62),
    (18, 22, 37, 56, 68, 109, 103, 77),
    (24, 35, 55, 64, 81, 104, 113, 92),
    (49, 64, 78, 87, 103, 121, 120, 101),
    (72, 92, 95, 98, 112, 100, 103, 99),
)
_CHROMA_TABLE = (
    (17, 18, 24, 47, 99, 99, 99, 99),
    (18, 21, 26, 66, 99, 99, 99, 99),
    (24, 26, 56, 99, 99, 99, 99, 99),
    (47, 66, 99, 99, 99, 99, 99, 99),
    (99, 99, 99, 99, 99, 99, 99, 99),
    (99, 99, 99, 99, 99, 99, 99, 99),
    (99, 99, 99, 99, 99, 99, 99, 99),
    (99, 99, 99, 99, 99, 99, 99, 99),
)


def _as_float32(x: torch.Tensor) -> torch.Tensor:
    return x.float() if x.dtype != torch.float32 else x


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """sRGB encoding (IEC 61966-2-1 OETF) of linear values; float32 out, any shape.

    ``12.92·x`` below 0.0031308, ``1.055·x^(1/2.4) − 0.055`` above; negative values follow the
    linear segment. No clipping: clip before if you need [0, 1].
    """
    with torch.autocast(x.device.type, enabled=False):
        x = _as_float32(x)
        # clamp_min keeps the unused pow branch finite, so torch.where gets no NaN gradient.
        power = 1.055 * x.clamp_min(0.0031308).pow(1.0 / 2.4) - 0.055
        return torch.where(x <= 0.0031308, 12.92 * x, power)


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`linear_to_srgb` (sRGB EOTF); float32 out, any shape."""
    with torch.autocast(x.device.type, enabled=False):
        x = _as_float32(x)
        power = ((x.clamp_min(0.04045) + 0.055) / 1.055).pow(2.4)
        return torch.where(x <= 0.04045, x / 12.92, power)


def _dct_matrix(device: torch.device) -> torch.Tensor:
    """Orthonormal 8-point DCT-II matrix; ``C @ block @ C.T`` is JPEG's forward DCT."""
    k = torch.arange(8, dtype=torch.float64)
    c = torch.cos((2 * k[None, :] + 1) * k[:, None] * math.pi / 16) * math.sqrt(2 / 8)
    c[0] /= math.sqrt(2)
    return c.to(device=device, dtype=torch.float32)


def _quant_tables(quality: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """IJG-scaled luma and chroma tables, ``(B, 1, 1, 1, 8, 8)`` each, for qualities in [1, 100]."""
    q = quality.to(torch.float32).clamp(1, 100)
    scale = torch.where(q < 50, 5000.0 / q, 200.0 - 2.0 * q).view(-1, 1, 1, 1, 1, 1)
    out = []
    for table in (_LUMA_TABLE, _CHROMA_TABLE):
        base = torch.tensor(table, dtype=torch.float32, device=quality.device)
        out.append(torch.floor((base * scale + 50.0) / 100.0).clamp(1, 255))
    return out[0], out[1]


def _blockwise(plane: torch.Tensor, table: torch.Tensor, dct: torch.Tensor) -> torch.Tensor:
    """DCT-quantise-dequantise-IDCT of ``(B, C, H, W)`` planes (values centred on 0) in 8×8 blocks."""
    b, c, h, w = plane.shape
    ph, pw = (-h) % 8, (-w) % 8
    if ph or pw:
        plane = F.pad(plane, (0, pw, 0, ph), mode="replicate")
    hh, ww = plane.shape[-2:]
    blocks = plane.reshape(b, c, hh // 8, 8, ww // 8, 8).permute(0, 1, 2, 4, 3, 5)
    coeffs = dct @ blocks @ dct.T
    coeffs = torch.round(coeffs / table) * table
    blocks = dct.T @ coeffs @ dct
    plane = blocks.permute(0, 1, 2, 4, 3, 5).reshape(b, c, hh, ww)
    return plane[..., :h, :w]


@torch.no_grad()
def _jpeg(srgb: torch.Tensor, quality: torch.Tensor) -> torch.Tensor:
    b, _, h, w = srgb.shape
    x = srgb.clamp(0, 1) * 255.0
    r, g, bl = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    # JFIF full-range YCbCr, level-shifted by −128 for the DCT.
    y = 0.299 * r + 0.587 * g + 0.114 * bl - 128.0
    cb = -0.168736 * r - 0.331264 * g + 0.5 * bl
    cr = 0.5 * r - 0.418688 * g - 0.081312 * bl
    chroma = torch.cat([cb, cr], dim=1)
    ph, pw = h % 2, w % 2
    if ph or pw:
        chroma = F.pad(chroma, (0, pw, 0, ph), mode="replicate")
    chroma = F.avg_pool2d(chroma, 2)  # 4:2:0
    dct = _dct_matrix(srgb.device)
    luma_q, chroma_q = _quant_tables(quality)
    y = _blockwise(y, luma_q, dct)
    chroma = _blockwise(chroma, chroma_q, dct)
    chroma = F.interpolate(chroma, scale_factor=2, mode="bilinear", align_corners=False)[..., :h, :w]
    y = y + 128.0
    cb, cr = chroma[:, 0:1], chroma[:, 1:2]
    rgb = torch.cat([y + 1.402 * cr, y - 0.344136 * cb - 0.714136 * cr, y + 1.772 * cb], dim=1)
    return torch.round(rgb.clamp(0, 255)) / 255.0


def jpeg_compress(srgb: torch.Tensor, quality: int | torch.Tensor) -> torch.Tensor:
    """JPEG-like compression of an sRGB image in [0, 1]; gradients pass straight through.

    Shape: ``(B, 3, H, W)`` in and out (any H, W; blocks are edge-padded). ``quality`` is an int
    or a ``(B,)`` tensor in [1, 100] (IJG scaling of the Annex K tables); an item with quality
    ``<= 0`` is left uncompressed.
    """
    with torch.autocast(srgb.device.type, enabled=False):
        srgb = _as_float32(srgb)
        b = srgb.shape[0]
        q = torch.as_tensor(quality, device=srgb.device).reshape(-1).expand(b)
        compressed = _jpeg(srgb.detach(), q)
        keep = (q <= 0).view(b, 1, 1, 1)
        compressed = torch.where(keep, srgb.detach(), compressed)
        return srgb + (compressed - srgb.detach())


def _per_item(value: float | torch.Tensor | None, b: int, device: torch.device, default: float,
              channels: int = 1) -> torch.Tensor:
    if value is None:
        value = default
    t = torch.as_tensor(value, dtype=torch.float32, device=device)
    if t.dim() == 0:
        t = t.expand(b)
    if channels == 1:
        return t.reshape(-1, 1, 1, 1).expand(b, 1, 1, 1)
    return t.reshape(-1, channels, 1, 1).expand(b, channels, 1, 1)


def to_photo(
    radiance: torch.Tensor,
    *,
    exposure: float | torch.Tensor = 1.0,
    white_balance: torch.Tensor | tuple[float, float, float] | None = None,
    clip_budget: float | torch.Tensor | None = None,
    noise_std: float | torch.Tensor = 0.0,
    jpeg_quality: int | torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    quantize: bool = True,
) -> torch.Tensor:
    """Linear radiance to an sRGB photo in [0, 1], float32.

    Shape: ``(B, 3, H, W)`` in and out.

    Args:
        radiance: linear radiance (the renderer's output).
        exposure: gain, scalar or ``(B,)``.
        white_balance: per-channel gains, ``(3,)`` or ``(B, 3)``; ``None`` = no change.
        clip_budget: largest share of pixels allowed to clip, scalar or ``(B,)``: where more of
            them would exceed 1 after the gains, the exposure is lowered until exactly that share
            does (the quantile of the brightest channel), by at most
            :data:`MAX_HIGHLIGHT_DARKENING`; ``None`` = no protection.
        noise_std: sensor noise at full scale (linear), scalar or ``(B,)``; the standard deviation
            is ``noise_std · sqrt(0.9·x + 0.1)`` (shot noise plus a read-noise floor).
        jpeg_quality: ``None`` (no JPEG), an int or a ``(B,)`` tensor (``<= 0`` = no JPEG for that item).
        generator: source of the noise (required for deterministic noise).
        quantize: round to 8-bit codes (gradients pass straight through).
    """
    if radiance.dim() != 4 or radiance.shape[1] != 3:
        raise ValueError(f"radiance must be (B, 3, H, W), got {tuple(radiance.shape)}")
    with torch.autocast(radiance.device.type, enabled=False):
        x = _as_float32(radiance)
        b, device = x.shape[0], x.device
        x = x * _per_item(exposure, b, device, 1.0)
        if white_balance is not None:
            x = x * _per_item(white_balance, b, device, 1.0, channels=3)
        if clip_budget is not None:
            x = x * _highlight_gain(x.detach(), _per_item(clip_budget, b, device, 1.0).reshape(b))
        std = _per_item(noise_std, b, device, 0.0)
        if bool((std > 0).any()):
            noise = torch.randn(x.shape, generator=generator, device=device, dtype=torch.float32)
            x = x + noise * std * torch.sqrt(0.9 * x.detach().clamp(0, 1) + 0.1)
        srgb = linear_to_srgb(x.clamp(0, 1))
        if jpeg_quality is not None:
            srgb = jpeg_compress(srgb, jpeg_quality)
        if quantize:
            srgb = srgb + (torch.round(srgb.detach() * 255.0) / 255.0 - srgb.detach())
        return srgb


#: Highlight protection darkens a photo by at most this factor (about 1.6 stops): a phone meters
#: the whole frame, so a mirror-like material's small, very bright glint still clips instead of
#: turning the rest of the photo black.
MAX_HIGHLIGHT_DARKENING: float = 3.0


def _highlight_gain(x: torch.Tensor, budget: torch.Tensor, sample: bool = False) -> torch.Tensor:
    """``(B, 1, 1, 1)`` gains in [1 / MAX_HIGHLIGHT_DARKENING, 1] that leave at most ``budget`` of
    each item's pixels above 1 where the floor allows (``sample``: see :func:`highlight_gain`)."""
    brightest = x.amax(1).flatten(1)  # (B, N)
    n = brightest.shape[1]
    gains = torch.ones(x.shape[0], device=x.device, dtype=x.dtype)
    for i in range(x.shape[0]):
        share = float(budget[i].clamp(0.0, 1.0))
        if sample:
            # The rank-th brightest of n samples has an expected share rank / (n + 1) above it.
            rank = min(max(share * (n + 1), 1.0), float(n))
            top = torch.topk(brightest[i], math.ceil(rank)).values
            lo = math.floor(rank)
            level = top[lo - 1] + (rank - lo) * (top[-1] - top[lo - 1])
        else:
            allowed = int(math.floor(share * n))
            if allowed >= n:
                continue
            # The (allowed + 1)-th brightest pixel is brought down to 1: at most `allowed` stay above.
            level = torch.topk(brightest[i], allowed + 1).values[-1]
        if float(level) > 1.0:
            gains[i] = max(1.0 / float(level), 1.0 / MAX_HIGHLIGHT_DARKENING)
    return gains.reshape(-1, 1, 1, 1)


def highlight_gain(
    radiance: torch.Tensor,
    clip_budget: float | torch.Tensor,
    *,
    exposure: float | torch.Tensor = 1.0,
    white_balance: torch.Tensor | tuple[float, float, float] | None = None,
    sample: bool = False,
) -> torch.Tensor:
    """The gain :func:`to_photo`'s highlight protection applies to a photo of ``radiance``.

    Meters one image and applies the result to another: a tile of a large photo is exposed for
    the whole photo, so the gain is computed from a render of the photo and passed to
    ``to_photo(tile, exposure=exposure · gain, clip_budget=None)``. With ``sample=True`` the
    pixels are a sample of a much larger photo's: the level brought down to 1 is the order
    statistic with an expected share ``clip_budget`` above it (rank ``budget · (n + 1)`` from the
    top, interpolated; at least the brightest), instead of the ``floor(budget · n) + 1``-th
    brightest that caps an ``n``-pixel photo's own clipped share (one rank lower, a bias of
    ``1 / (budget · n)`` in the share when few pixels are allowed).

    Shape: ``radiance`` ``(B, 3, H, W)``; ``clip_budget`` and ``exposure`` scalar or ``(B,)``,
    ``white_balance`` ``(3,)`` or ``(B, 3)``. Returns ``(B,)`` gains in
    ``[1 / MAX_HIGHLIGHT_DARKENING, 1]``, float32.
    """
    with torch.autocast(radiance.device.type, enabled=False):
        x = _as_float32(radiance.detach())
        b, device = x.shape[0], x.device
        x = x * _per_item(exposure, b, device, 1.0)
        if white_balance is not None:
            x = x * _per_item(white_balance, b, device, 1.0, channels=3)
        return _highlight_gain(x, _per_item(clip_budget, b, device, 1.0).reshape(b), sample).reshape(b)


@dataclass(frozen=True)
class PhotoParams:
    """Per-item camera settings for :func:`to_photo` (all tensors, batch first).

    Attributes:
        exposure: ``(B,)`` gains.
        white_balance: ``(B, 3)`` channel gains (green = 1).
        clip_budget: ``(B,)`` largest share of clipped pixels (highlight protection), or ``None``
            (off).
        noise_std: ``(B,)`` noise at full scale.
        jpeg_quality: ``(B,)`` int64, 0 = not compressed.
    """

    exposure: torch.Tensor
    white_balance: torch.Tensor
    noise_std: torch.Tensor
    jpeg_quality: torch.Tensor
    clip_budget: torch.Tensor | None = None

    def as_kwargs(self) -> dict[str, torch.Tensor]:
        """Keyword arguments of :func:`to_photo`."""
        return {
            "exposure": self.exposure,
            "white_balance": self.white_balance,
            "noise_std": self.noise_std,
            "jpeg_quality": self.jpeg_quality,
            "clip_budget": self.clip_budget,
        }


def sample_photo_params(
    batch: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    exposure_log_std: float = 0.25,
    white_balance_std: float = 0.04,
    noise_std_range: tuple[float, float] = (0.002, 0.02),
    jpeg_probability: float = 0.7,
    jpeg_quality_range: tuple[int, int] = (70, 98),
    clip_budget_range: tuple[float, float] | None = (1e-4, 3e-2),
) -> PhotoParams:
    """Random phone-camera settings, drawn on the CPU from ``generator`` (deterministic per seed).

    Exposure is log-normal around 1; white balance gains are ``1 + N(0, std)`` on red and blue;
    noise is log-uniform in ``noise_std_range``; JPEG is applied with ``jpeg_probability`` at a
    uniform integer quality in ``jpeg_quality_range``. The clip budget (highlight protection) is
    log-uniform in ``clip_budget_range`` (``None``: off). Its default matches the ~60 real flash
    photos of ``../shared/data/real``: their clipped share has a median of 0.15 %, 90 % of them
    stay under 1.5 % and the worst has 12 %. Without it, a third of the rendered flash photos
    clipped more than 5 % of their pixels and one in eight more than 20 %.
    """
    g = generator
    exposure = torch.exp(torch.randn(batch, generator=g) * exposure_log_std)
    wb = 1.0 + torch.randn(batch, 3, generator=g) * white_balance_std
    wb[:, 1] = 1.0
    lo, hi = math.log(noise_std_range[0]), math.log(noise_std_range[1])
    noise = torch.exp(lo + (hi - lo) * torch.rand(batch, generator=g))
    quality = torch.randint(jpeg_quality_range[0], jpeg_quality_range[1] + 1, (batch,), generator=g)
    use = torch.rand(batch, generator=g) < jpeg_probability
    quality = torch.where(use, quality, torch.zeros_like(quality))
    budget = None
    if clip_budget_range is not None:
        # Drawn last, so the other settings keep their draws.
        lo, hi = math.log(clip_budget_range[0]), math.log(clip_budget_range[1])
        budget = torch.exp(lo + (hi - lo) * torch.rand(batch, generator=g))
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return PhotoParams(exposure.to(dev), wb.clamp_min(0.5).to(dev), noise.to(dev), quality.to(dev),
                       None if budget is None else budget.to(dev))
