"""The paper's evaluation metrics, MS-SSIM, and the trivial baseline.

All functions take stacked SVBRDF tensors ``(B, 10, H, W)`` in the in-memory conventions of
:mod:`surfacenet_cli.conventions` (linear maps, unit normals +Y up, perceptual roughness) and
return one value per batch item, so that a caller can average over a dataset (the paper reports
the mean over test images of the per-image RMSE; so do we).

=============  ===========================================================================
metric         definition
=============  ===========================================================================
map RMSE       per map, over pixels and channels, of the stored [0, 1] encoding: normals as
               (n + 1) / 2, the other maps linear (as the paper, after Deschaintre et al.)
rendering      RMSE over the 5 flash renderings of :func:`render.paper_eval_scenes` (camera and
RMSE           flash above the centre and the four quadrants), predicted vs true maps, on the
               renders clipped to [0, 1] and sRGB-encoded (what an 8-bit picture holds)
MS-SSIM        per map, on the same [0, 1] encoding, data range 1 (pytorch-msssim; a
               smaller window for images under 161 px; NaN under 33 px, see :func:`msssim`)
=============  ===========================================================================

The trivial baseline (:func:`trivial_baseline`) predicts a flat normal (0, 0, 1), the input
photo (linearised) as diffuse, roughness 0.5 and specular 0.04.
"""

from __future__ import annotations

import torch
from pytorch_msssim import ms_ssim

from ..conventions import CHANNEL_SLICES, MAP_NAMES, TOTAL_CHANNELS
from ..rendering import render as _render

__all__ = [
    "METRIC_NAMES",
    "encode_for_metrics",
    "map_rmse",
    "eval_renders",
    "rendering_rmse",
    "msssim_window",
    "msssim",
    "map_msssim",
    "trivial_baseline",
    "svbrdf_metrics",
]

#: Keys of :func:`svbrdf_metrics`, in table order.
METRIC_NAMES: tuple[str, ...] = (
    *MAP_NAMES,
    "rendering",
    *(f"msssim_{name}" for name in MAP_NAMES),
)

# MS-SSIM's five levels need the smaller side > 16 (win - 1) (pytorch-msssim asserts it).
_MSSSIM_WINDOWS = (11, 9, 7, 5, 3)


def _check(svbrdf: torch.Tensor, what: str) -> None:
    if svbrdf.ndim != 4 or svbrdf.shape[1] != TOTAL_CHANNELS:
        raise ValueError(f"{what} must be (B, {TOTAL_CHANNELS}, H, W), got {tuple(svbrdf.shape)}")


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    _check(pred, "pred")
    _check(target, "target")
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")


def encode_for_metrics(svbrdf: torch.Tensor) -> torch.Tensor:
    """The stored [0, 1] encoding the paper measures in.

    Shape: ``(B, 10, H, W)`` -> ``(B, 10, H, W)`` float32; normals ``(n + 1) / 2``, the other maps
    as they are (linear), everything clipped to [0, 1].
    """
    _check(svbrdf, "svbrdf")
    out = svbrdf.float().clone()
    sl = CHANNEL_SLICES["normal"]
    out[:, sl] = (out[:, sl] + 1.0) * 0.5
    return out.clamp(0.0, 1.0)


def map_rmse(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-map RMSE in the stored encoding (:func:`encode_for_metrics`).

    Returns:
        ``{map name: (B,) float32}``.
    """
    _check_pair(pred, target)
    p, t = encode_for_metrics(pred), encode_for_metrics(target)
    return {name: ((p[:, sl] - t[:, sl]) ** 2).mean(dim=(1, 2, 3)).sqrt() for name, sl in CHANNEL_SLICES.items()}


def eval_renders(svbrdf: torch.Tensor, scenes=None) -> torch.Tensor:
    """The evaluation renderings of a material: clipped to [0, 1], sRGB-encoded.

    Args:
        svbrdf: ``(B, 10, H, W)``.
        scenes: a :class:`render.Scene` batch of S scenes, each used for every material
            (default: the 5 of :func:`render.paper_eval_scenes`).

    Returns:
        ``(B, S, 3, H, W)`` float32.
    """
    _check(svbrdf, "svbrdf")
    if scenes is None:
        scenes = _render.paper_eval_scenes(device=svbrdf.device)
    b, s = svbrdf.shape[0], scenes.batch_size
    # Material-major pairing: [m0 s0, m0 s1, ..., m1 s0, ...].
    radiance = _render.render(svbrdf.float().repeat_interleave(s, 0), scenes.repeat(b))
    return _render.linear_to_srgb(radiance.float().clamp(0.0, 1.0)).view(b, s, *radiance.shape[1:])


def rendering_rmse(pred: torch.Tensor, target: torch.Tensor, scenes=None, *,
                   target_renders: torch.Tensor | None = None) -> torch.Tensor:
    """RMSE between the evaluation renderings (:func:`eval_renders`) of two materials.

    ``target_renders`` (``(B, S, 3, H, W)``, from :func:`eval_renders`) saves rendering the
    target again when it is scored against several predictions.

    Returns:
        ``(B,)`` float32: the RMSE over the S renderings, pixels and channels together.
    """
    _check_pair(pred, target)
    if target_renders is None:
        target_renders = eval_renders(target, scenes)
    diff = eval_renders(pred, scenes) - target_renders
    return (diff**2).mean(dim=(1, 2, 3, 4)).sqrt()


def msssim_window(size: int) -> int | None:
    """The Gaussian window used for MS-SSIM on images whose smaller side is ``size``.

    pytorch-msssim's five levels need ``size > 16 (win - 1)``: 11 (the standard) from 161 px,
    then the largest of 9, 7, 5, 3 that fits; None (metric undefined) at 32 px and below.
    """
    for win in _MSSSIM_WINDOWS:
        if size > 16 * (win - 1):
            return win
    return None


def msssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """MS-SSIM per batch item of two ``(B, C, H, W)`` images in [0, 1] (data range 1).

    Uses the standard five scales and weights; the window shrinks for small images
    (:func:`msssim_window`). Returns ``(B,)`` float32, NaN where the image is too small.
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"expected two equal (B, C, H, W) shapes, got {tuple(x.shape)} and {tuple(y.shape)}")
    win = msssim_window(min(x.shape[-2:]))
    if win is None:
        return torch.full((x.shape[0],), float("nan"), device=x.device)
    return ms_ssim(x.float(), y.float(), data_range=1.0, size_average=False, win_size=win)


def map_msssim(pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-map MS-SSIM in the stored encoding; ``{map name: (B,)}`` (higher is better)."""
    _check_pair(pred, target)
    p, t = encode_for_metrics(pred), encode_for_metrics(target)
    return {name: msssim(p[:, sl], t[:, sl]) for name, sl in CHANNEL_SLICES.items()}


def trivial_baseline(photo: torch.Tensor) -> torch.Tensor:
    """The trivial prediction for a photo: what a method must beat to be worth running.

    Args:
        photo: ``(B, 3, H, W)`` sRGB-encoded in [0, 1].

    Returns:
        ``(B, 10, H, W)`` float32: diffuse = the photo linearised (clipped to [0, 1]), normal
        (0, 0, 1), roughness 0.5, specular 0.04.
    """
    if photo.ndim != 4 or photo.shape[1] != 3:
        raise ValueError(f"photo must be (B, 3, H, W), got {tuple(photo.shape)}")
    b, _, h, w = photo.shape
    out = photo.new_zeros((b, TOTAL_CHANNELS, h, w), dtype=torch.float32)
    out[:, CHANNEL_SLICES["diffuse"]] = _render.srgb_to_linear(photo.float().clamp(0.0, 1.0))
    out[:, CHANNEL_SLICES["normal"].start + 2] = 1.0
    out[:, CHANNEL_SLICES["roughness"]] = 0.5
    out[:, CHANNEL_SLICES["specular"]] = 0.04
    return out


def normal_correlation(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per item, the mean over x and y of the Pearson correlation of the predicted and true
    normal components over the pixels (``scripts/normal_signal.py``'s ``correlation``).

    A model that has learned relief scores well above 0; flat predictions score 0 (a component
    with no variance counts as 0, as in the script). Shape: ``(B, 10, H, W)`` twice -> ``(B,)``.
    """
    _check_pair(pred, target)
    sl = CHANNEL_SLICES["normal"]
    p = pred[:, sl][:, :2].double().flatten(2)
    t = target[:, sl][:, :2].double().flatten(2)
    p, t = p - p.mean(-1, keepdim=True), t - t.mean(-1, keepdim=True)
    sp, st = p.pow(2).mean(-1).sqrt(), t.pow(2).mean(-1).sqrt()
    corr = (p * t).mean(-1) / (sp * st).clamp_min(1e-300)
    corr = torch.where((sp > 1e-6) & (st > 1e-6), corr, torch.zeros_like(corr))
    return corr.mean(-1).float()


def svbrdf_metrics(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    scenes=None,
    with_msssim: bool = True,
    target_renders: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Every metric of :data:`METRIC_NAMES` per batch item: ``{name: (B,) float32}``.

    Keys: the four map names (RMSE), ``rendering`` (rendering RMSE), and ``msssim_{map}``
    (left out when ``with_msssim`` is False). ``target_renders``: see :func:`rendering_rmse`.
    """
    out = map_rmse(pred, target)
    out["rendering"] = rendering_rmse(pred, target, scenes, target_renders=target_renders)
    if with_msssim:
        out.update({f"msssim_{name}": value for name, value in map_msssim(pred, target).items()})
    return out
