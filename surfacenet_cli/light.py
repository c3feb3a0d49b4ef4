"""Where a photo's co-located flash is, and the light-offset input channels built from it (numpy).

A phone photo of a flat surface taken from straight above with the flash on is lit by a point
light close to the camera. The network gets the light's position as per-pixel "light-offset"
channels (:data:`LIGHT_ENCODING`); in training they are exact (from the renderer's scene), at
capture time they come from :func:`estimate_flash`, which fits a flash falloff to the photo.

Conventions
-----------
* Image coordinates are photo pixels: ``x`` is the column, ``y`` the row, row 0 at the top;
  pixel ``(i, j)`` covers ``[j, j + 1) × [i, i + 1)``, its centre is ``(j + 0.5, i + 0.5)``.
* :class:`FlashEstimate` gives the flash's foot point (the surface point straight below the
  light) in those coordinates, possibly outside ``[0, W] × [0, H]`` (a crop of a larger photo),
  and the light's height above the surface, in photo pixels.
* :func:`light_channels` returns ``(H, W, 3)``: the lateral offset from each pixel centre to the
  light divided by the light's height, in a frame with ``x`` right and ``y`` **up** (as normal
  maps): ``((x − (j + 0.5)) / h, ((i + 0.5) − y) / h, 1)``, i.e. the tangents of the incidence
  angle's components, plus a constant 1 that tells the network a light is known. Without a flash
  every channel is 0 ("light unknown"). Under image flips channels 0 and 1 transform like normal
  map ``x`` and ``y``.

Image formation assumed by the estimator
----------------------------------------
A point light at height ``h`` above the foot point ``c`` gives a surface point at distance
``r = |p − c|`` the irradiance ``I · h / (h² + r²)^{3/2}`` (inverse square times cosine), so a
Lambertian surface's brightness falls off as ``f = (h² / (h² + r²))^{3/2} = (1 + t²)^{-3/2}``
with ``t = r / h``. A glossy surface adds a specular lobe at the foot point (light and camera
together: the half vector is the direction to the camera), ``f · G_α(t)`` for GGX roughness
``α``. The photo's luminance is modelled as ``Y ≈ A f + S f G_α + b`` (``A, S, b ≥ 0``; ``b`` is
ambient light), times an unknown albedo texture; clipped pixels are left out.

Method
------
1. Area-average the luminance to a working image of at most 64 px on the long side (sampling a
   sub-grid of each block, so an 8k photo costs as little as a 1k one).
2. Exhaustive search of the Lambertian falloff on a 32-px version: every foot point on a grid
   extending :data:`SEARCH_MARGIN` of the long side beyond each border, heights over
   :data:`HEIGHT_RANGE`; ``A, b`` in closed form, all foot points at once by FFT correlation.
3. Levenberg-Marquardt refinement of ``(c, h, α)`` from the best two foot points and from the
   brightest spot (``A, S, b`` re-solved at every step), with weights that make the fit relative
   (albedo texture is a multiplicative error) and robust (glints, mortar lines), and a Gaussian
   prior on ``ln h`` (:data:`HEIGHT_PRIOR`): the photo alone often cannot tell a broad specular
   lobe or an albedo trend from a lower light.
4. Confidence (:func:`_confidence`): on blocks of 4×4 working pixels (texture averages out,
   a falloff does not), the share of the variance the model explains beyond what a plane
   explains (a vignette, a distant lamp, a sky gradient are planes; a flat-lit or naturally lit
   flat patch is nearly uniform), and the depth of the Lambertian falloff over the photo; a
   sharp specular lobe without a falloff counts up to :data:`LOBE_ONLY_CONFIDENCE`.

A flash whose foot point lies well outside the photo shows only a flank of its falloff, which
a lamp beside the patch (or an albedo trend) gives as well: it is confident only when the
falloff explains nearly all of the photo. Metal and mirror-like photos show the flash as a
highlight only: the foot point is good, the height is the prior's, the confidence at most
:data:`LOBE_ONLY_CONFIDENCE`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .colorspace import REC709_LUMA

__all__ = [
    "LIGHT_ENCODING",
    "LIGHT_CHANNELS",
    "LIGHT_MODES",
    "FlashEstimate",
    "estimate_flash",
    "light_channels",
    "light_field",
    "SEARCH_MARGIN",
    "HEIGHT_RANGE",
    "HEIGHT_PRIOR",
    "LOBE_ONLY_CONFIDENCE",
    "DEFAULT_MIN_CONFIDENCE",
    "MIN_SIDE",
]

#: The model contract's name for the encoding of :func:`light_channels`.
LIGHT_ENCODING = "flash-offset"
#: Channels of :func:`light_channels`.
LIGHT_CHANNELS = 3
#: How capture tells a model with light channels where the flash is: ``auto`` estimates it
#: (:func:`estimate_flash`), ``none`` says the light is unknown.
LIGHT_MODES: tuple[str, ...] = ("auto", "none")

#: The foot point is searched up to this fraction of the long side beyond each border.
SEARCH_MARGIN: float = 0.5
#: Heights searched, as multiples of the photo's long side.
HEIGHT_RANGE: tuple[float, float] = (0.3, 3.0)
#: Prior on the light's height: (median as a multiple of the photo's long side, standard
#: deviation of ln h). A phone over the patch (55-72° across the long side, flash at the lens)
#: has its flash 0.69-0.96 long sides up; the des19 renders' fitted spread (35-50°, flash at
#: ~0.54 of the camera's height) 0.58-0.86. The photo alone often cannot tell a broad specular
#: lobe or an albedo trend from a lower light; where it can (a clean falloff) the data win.
HEIGHT_PRIOR: tuple[float, float] = (0.75, 0.3)
#: Largest confidence of a fit whose flash shows as a specular lobe only (no Lambertian falloff).
LOBE_ONLY_CONFIDENCE: float = 0.6
#: Photos with fewer pixels than this on a side get no estimate (None).
MIN_SIDE: int = 8
#: Default ``min_confidence`` of :func:`estimate_flash` (tuned on renders: flash vs natural light).
DEFAULT_MIN_CONFIDENCE: float = 0.5

# Long side of the working image (the exhaustive search runs at half of it).
_WORK_SIDE = 64
# Heights of the exhaustive search (log-spaced over HEIGHT_RANGE).
_N_HEIGHTS = 16
# At least this many samples per working pixel along each axis are averaged (more is slower
# without being more accurate: the falloff is far smoother than a working pixel).
_SAMPLES_PER_BLOCK = 8
# Linear values at or above this (any channel) count as clipped: their true value is unknown.
_CLIP_LEVEL = 0.98
# GGX alphas of the specular lobe: range and start of the refinement. Broader lobes than 0.4
# have nearly the falloff's shape and would take its place (at another height).
_ALPHA_RANGE = (0.03, 0.4)
_ALPHA_START = 0.2
# Confidence ramps (0 to 1) on the explained variance beyond a plane's and on the falloff's depth.
_EXCESS_RAMP = (0.2, 0.4)
_DEPTH_RAMP = (0.0, 0.3)
# ... or on the share of the plane's residual the model removes, with the model's explained share.
_REMOVED_RAMP = (0.93, 0.99)
_R2_RAMP = (0.95, 0.99)
# ... and, for a specular lobe alone, on its depth and (falling) on its GGX alpha.
_LOBE_DEPTH_RAMP = (1.0, 3.0)
_LOBE_ALPHA_RAMP = (0.15, 0.3)
# The fit statistics are computed on blocks of _POOL × _POOL working pixels.
_POOL = 4
# Foot points of the exhaustive search refined (besides the brightest spot).
_GRID_STARTS = 2
# Strength of the height prior: the residuals count as (working pixels / _PRIOR_K) independent
# ones (texture errors are correlated over many working pixels).
_PRIOR_K = 128.0
# Reweighting rounds and Levenberg-Marquardt iterations per round of the refinement.
_ROUNDS = 3
_ITERATIONS = 20
# A step that lowers the cost by less than this share ends a round.
_CONVERGED = 1e-4
# Cauchy scale of the robust weights, in robust standard deviations of the relative residual.
_ROBUST_C = 2.5


@dataclass(frozen=True)
class FlashEstimate:
    """A flash's position relative to a photo (see the module docstring for the conventions).

    Attributes:
        x: column of the foot point (the surface point straight below the light), photo pixels.
        y: row of the foot point, photo pixels, row 0 at the top.
        height: the light's height above the surface plane, photo pixels (> 0).
        confidence: in [0, 1]; how well a flash falloff explains the photo.
    """

    x: float
    y: float
    height: float
    confidence: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x) and math.isfinite(self.y)):
            raise ValueError(f"flash foot point must be finite, got ({self.x}, {self.y})")
        if not (math.isfinite(self.height) and self.height > 0):
            raise ValueError(f"flash height must be finite and > 0, got {self.height}")
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"flash confidence must be in [0, 1], got {self.confidence}")


def light_channels(height: int, width: int, flash: FlashEstimate | None, *, dtype=np.float32) -> np.ndarray:
    """The light-offset input channels of an ``height × width`` photo.

    Shape: ``(height, width, 3)`` of ``dtype``: channel 0 = ``(flash.x − (j + 0.5)) / flash.height``,
    channel 1 = ``((i + 0.5) − flash.y) / flash.height`` (y up: row 0 is the top), channel 2 = 1.
    With ``flash`` None every channel is 0 (the "light unknown" input).

    Raises:
        ValueError: a non-positive size, a non-float dtype or a ``flash`` of the wrong type.
    """
    for name, n in (("height", height), ("width", width)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            raise ValueError(f"light_channels: {name} must be a positive integer, got {n!r}")
    rows = np.arange(int(height), dtype=np.float64) + 0.5
    cols = np.arange(int(width), dtype=np.float64) + 0.5
    return np.ascontiguousarray(light_field(flash, rows, cols, dtype=dtype).transpose(1, 2, 0))


def light_field(flash: FlashEstimate | None, rows: np.ndarray, cols: np.ndarray, *, dtype=np.float32) -> np.ndarray:
    """The light-offset channels at a grid of points, channels first (one tile's worth, without a photo-sized copy).

    Args:
        flash: the photo's flash, or None ("light unknown": all zeros).
        rows: ``(h,)`` the points' ``y`` in photo pixels (``i + 0.5`` is row ``i``'s centre).
        cols: ``(w,)`` the points' ``x`` in photo pixels.
        dtype: a float dtype of the result.

    Returns:
        ``(3, h, w)`` of ``dtype``: ``((flash.x − x) / h, (y − flash.y) / h, 1)`` at every
        ``(y, x)`` of ``rows × cols``, as :func:`light_channels` defines them.

    Raises:
        ValueError: a non-float dtype, a ``flash`` of the wrong type or rows/cols that are not 1-D.
    """
    dt = np.dtype(dtype)
    if not np.issubdtype(dt, np.floating):
        raise ValueError(f"light_channels: dtype must be a float type, got {dt}")
    if flash is not None and not isinstance(flash, FlashEstimate):
        raise ValueError(f"light_channels: flash must be a FlashEstimate or None, got {type(flash).__name__}")
    rows, cols = np.asarray(rows, dtype=np.float64), np.asarray(cols, dtype=np.float64)
    if rows.ndim != 1 or cols.ndim != 1:
        raise ValueError(f"light_field: rows and cols must be 1-D, got shapes {rows.shape} and {cols.shape}")
    out = np.zeros((LIGHT_CHANNELS, rows.size, cols.size), dtype=dt)
    if flash is None:
        return out
    # float64 offsets, then one cast: float32 pixel indices of an 8k photo lose the half pixel.
    out[0] = ((flash.x - cols) / flash.height)[None, :]
    out[1] = ((rows - flash.y) / flash.height)[:, None]
    out[2] = 1.0
    return out


# ------------------------------------------------------------------------------ estimation


@dataclass(frozen=True)
class _Work:
    """The working image: luminance ``y`` and weights ``w`` (0 = clipped), ``(h, w)`` float64;
    one working pixel is ``block`` photo pixels, working pixel ``(i, j)`` has its centre at photo
    ``((j + 0.5) · block, (i + 0.5) · block)``."""

    y: np.ndarray
    w: np.ndarray
    block: float


def _check_image(image: object) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"estimate_flash: image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"estimate_flash: image must be (H, W, 3) linear RGB, got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"estimate_flash: image must be float linear RGB in [0, 1], got dtype {image.dtype}")
    return image


def _downsample(image: np.ndarray, side: int) -> _Work:
    """Area-average luminance to at most ``side`` pixels on the long side (aspect kept).

    Each working pixel averages a regular sub-grid of at least ``_SAMPLES_PER_BLOCK²`` samples of
    its block rather than all its pixels: the cost stays bounded for an 8k photo.
    """
    big, small = max(image.shape[:2]), min(image.shape[:2])
    block = max(1, math.ceil(big / side))
    # Keep the short side at >= 8 working pixels (a very elongated photo).
    block = max(1, min(block, small // 8))
    stride = max(1, block // _SAMPLES_PER_BLOCK)
    block = stride * math.ceil(block / stride)
    h, w = image.shape[0] // block, image.shape[1] // block
    n = block // stride
    samples = image[stride // 2: h * block: stride, stride // 2: w * block: stride]
    samples = np.asarray(samples[: h * n, : w * n], dtype=np.float32)
    clipped = samples.max(axis=2) >= _CLIP_LEVEL
    luma = samples @ np.asarray(REC709_LUMA, dtype=np.float32)
    y = luma.reshape(h, n, w, n).mean(axis=(1, 3), dtype=np.float64)
    frac = clipped.reshape(h, n, w, n).mean(axis=(1, 3), dtype=np.float64)
    if not np.all(np.isfinite(y)):
        raise ValueError("estimate_flash: image has non-finite values")
    # A partly clipped block's mean is biased low; leave it out of the fit.
    weight = (frac == 0).astype(np.float64)
    return _Work(y=y, w=weight, block=float(block))


def _pool2(work: _Work) -> _Work:
    """Halve the working image (2×2 means); an odd last row/column is dropped."""
    h, w = work.y.shape[0] // 2, work.y.shape[1] // 2
    if h < 4 or w < 4:
        return work
    wy = (work.y * work.w)[: 2 * h, : 2 * w].reshape(h, 2, w, 2).sum(axis=(1, 3))
    ww = work.w[: 2 * h, : 2 * w].reshape(h, 2, w, 2).sum(axis=(1, 3))
    y = np.where(ww > 0, wy / np.maximum(ww, 1e-12), work.y[: 2 * h, : 2 * w].reshape(h, 2, w, 2).mean(axis=(1, 3)))
    return _Work(y=y, w=ww / 4.0, block=work.block * 2)


def _falloff(dx: np.ndarray, dy: np.ndarray, height: np.ndarray) -> np.ndarray:
    """``(h² / (h² + r²))^{3/2}``, broadcast."""
    h2 = height * height
    q = h2 / (h2 + dx * dx + dy * dy)
    return q * np.sqrt(q)


def _solve_ab(s_ff, s_f, s_w, s_fy, s_y, s_yy):
    """Least squares ``a, b >= 0`` of ``y ≈ a f + b`` from weighted sums; returns ``(a, b, sse)``.

    Broadcasts over candidates. The constrained optimum is the unconstrained one when feasible,
    else the best with ``b = 0`` (``a ≥ 0`` then holds since ``s_fy ≥ 0`` for ``y ≥ 0``), else a
    constant.
    """
    det = s_ff * s_w - s_f * s_f
    safe = np.where(np.abs(det) > 1e-300, det, 1.0)
    a = (s_fy * s_w - s_f * s_y) / safe
    b = (s_ff * s_y - s_f * s_fy) / safe
    a0 = np.maximum(s_fy, 0.0) / np.maximum(s_ff, 1e-300)
    use_a0 = (b < 0) | (np.abs(det) <= 1e-300)
    a = np.where(use_a0, a0, a)
    b = np.where(use_a0, 0.0, b)
    const = a < 0
    a = np.where(const, 0.0, a)
    b = np.where(const, s_y / np.maximum(s_w, 1e-300), b)
    sse = s_yy - 2 * a * s_fy - 2 * b * s_y + a * a * s_ff + 2 * a * b * s_f + b * b * s_w
    return a, b, sse


def _grid_search(work: _Work, heights: np.ndarray, margin: int) -> np.ndarray:
    """SSE of the best ``a f + b`` for every foot point on the extended pixel grid and height.

    Foot points sit on working-pixel centres from ``-margin`` to ``size - 1 + margin``. The sums
    over pixels ``Σ w y f(p − c)`` are convolutions of ``w y`` with the (even) falloff kernel,
    done by FFT for all foot points at once.

    Returns the SSE, ``(n_heights, h + 2 margin, w + 2 margin)``.
    """
    y, w = work.y, work.w
    h, wd = y.shape
    ry, rx = h - 1 + margin, wd - 1 + margin
    shape = (h + 2 * ry, wd + 2 * rx)
    dy = np.arange(-ry, ry + 1, dtype=np.float64)[:, None]
    dx = np.arange(-rx, rx + 1, dtype=np.float64)[None, :]
    k = _falloff(dx[None], dy[None], heights[:, None, None])  # (n, 2ry+1, 2rx+1)
    fk = np.fft.rfft2(k, s=shape)
    fk2 = np.fft.rfft2(k * k, s=shape)
    fw = np.fft.rfft2(w, s=shape)
    fwy = np.fft.rfft2(w * y, s=shape)
    out = (slice(None), slice(h - 1, h - 1 + h + 2 * margin), slice(wd - 1, wd - 1 + wd + 2 * margin))
    s_f = np.fft.irfft2(fk * fw, s=shape)[out]
    s_ff = np.fft.irfft2(fk2 * fw, s=shape)[out]
    s_fy = np.fft.irfft2(fk * fwy, s=shape)[out]
    s_w, s_y, s_yy = w.sum(), (w * y).sum(), (w * y * y).sum()
    return _solve_ab(s_ff, s_f, s_w, s_fy, s_y, s_yy)[2]


def _lobe(t2: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX specular lobe of a co-located light over a flat surface, 1 at the foot point.

    At a point seen at ``tan θ = r / h`` from a light at the camera, the half vector makes the
    angle θ with the normal, so ``D(θ) / D(0) = α⁴ (1 + t²)² / (α² + t²)²`` and the
    Smith-Schlick visibility gives ``1 / (cos θ (1 − k) + k)²`` with ``k = α / 2`` (the
    renderer's model, see ``rendering/render.py``); ``t2 = tan² θ``.
    """
    a2 = alpha * alpha
    d = (a2 * (1 + t2) / (a2 + t2)) ** 2
    k = alpha / 2
    v = np.sqrt(1 / (1 + t2)) * (1 - k) + k
    return d / (v * v)


def _nnls(ata: np.ndarray, atb: np.ndarray, yty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Non-negative least squares from the normal equations, by enumerating the active sets.

    Shape: ``ata (n, m, m)``, ``atb (n, m)``, ``yty (n,)`` with small ``m``; returns the
    coefficients ``(n, m)`` and the residual sums of squares ``(n,)``. The full set is tried
    first: it is feasible for most candidates, and then the optimum.
    """
    n, m = atb.shape
    # A relative ridge keeps near-collinear bases (a very high light: falloff ≈ constant) solvable.
    ridge = 1e-10 * (np.einsum("nii->n", ata) + 1e-300)

    def solve(idx: list[int], rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sub = ata[rows][:, idx][:, :, idx] + ridge[rows, None, None] * np.eye(len(idx))
        coef = np.linalg.solve(sub, atb[rows][:, idx, None])[..., 0]
        beta = np.zeros((len(rows), m))
        beta[:, idx] = coef
        sse = yty[rows] - 2 * (beta * atb[rows]).sum(1) + np.einsum("ni,nij,nj->n", beta, ata[rows], beta)
        return beta, sse

    everything = np.arange(n)
    best, best_sse = solve(list(range(m)), everything)
    bad = np.flatnonzero(np.any(best < 0, axis=1))
    if len(bad):
        best_sse[bad] = np.inf
        for mask in range(1, 2**m - 1):
            idx = [i for i in range(m) if mask >> i & 1]
            beta, sse = solve(idx, bad)
            take = np.all(beta >= 0, axis=1) & (sse < best_sse[bad])
            best[bad[take]] = beta[take]
            best_sse[bad[take]] = sse[take]
        # No feasible subset (only with negative data): all coefficients 0.
        none = bad[~np.isfinite(best_sse[bad])]
        best[none] = 0.0
        best_sse[none] = yty[none]
    return best, best_sse


class _Fitter:
    """Weighted fits of ``A f + S f G_α + b`` (Lambertian falloff, specular lobe, ambient) on the
    working image, for batches of parameters ``(cx, cy, ln h, ln α)`` in working pixels, with a
    Gaussian prior on ``ln h`` (see :data:`HEIGHT_PRIOR`)."""

    def __init__(self, work: _Work) -> None:
        h, w = work.y.shape
        self.y = work.y.ravel()
        self.valid = work.w.ravel()
        yy, xx = np.mgrid[0:h, 0:w]
        self.px = xx.ravel() + 0.5
        self.py = yy.ravel() + 0.5
        self.weight = self.valid.copy()
        self.prior_mean = math.log(HEIGHT_PRIOR[0] * max(h, w))
        self.prior_weight = 0.0  # set by reweight: the prior's weight in units of the SSE

    def basis(self, params: np.ndarray) -> np.ndarray:
        """``(n, 3, P)``: falloff, falloff × lobe, 1."""
        cx, cy, lh = (params[:, i, None] for i in range(3))
        h = np.exp(lh)
        t2 = ((self.px[None] - cx) ** 2 + (self.py[None] - cy) ** 2) / (h * h)
        q = 1 / (1 + t2)
        f = q * np.sqrt(q)
        return np.stack([f, f * _lobe(t2, np.exp(params[:, 3, None])), np.ones_like(f)], 1)

    def fit(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(coefficients (n, m), cost (n,), model (n, P))`` under the current weights; the cost
        is the weighted SSE plus the height prior's penalty."""
        phi = self.basis(params)
        wphi = phi * self.weight[None, None]
        ata = np.einsum("nip,njp->nij", wphi, phi)
        atb = wphi @ self.y
        yty = np.full(len(params), float((self.weight * self.y * self.y).sum()))
        beta, sse = _nnls(ata, atb, yty)
        cost = sse + self.prior_weight * ((params[:, 2] - self.prior_mean) / HEIGHT_PRIOR[1]) ** 2
        return beta, cost, np.einsum("ni,nip->np", beta, phi)

    def reweight(self, model: np.ndarray) -> None:
        """Relative (``1 / model²``: albedo texture is a multiplicative error) and robust (Cauchy
        on the relative residual: glints, mortar lines) weights around ``model``; the prior's
        weight follows the new residual level."""
        m = np.maximum(model, 1e-3 * max(float(model.max()), 1e-12))
        rel = self.y / m - 1.0
        ok = self.valid > 0
        med = np.median(rel[ok])
        scale = 1.4826 * np.median(np.abs(rel[ok] - med)) + 1e-3
        robust = 1.0 / (1.0 + ((rel - med) / (_ROBUST_C * scale)) ** 2)
        self.weight = self.valid * robust / (m * m)
        # The data count as ok.sum() / _PRIOR_K independent residuals of the current mean square.
        mean_sq = float((self.weight * (self.y - model) ** 2).sum()) / max(int(ok.sum()), 1)
        self.prior_weight = _PRIOR_K * mean_sq

    def refine(self, start: np.ndarray, bounds: np.ndarray, iterations: int) -> np.ndarray:
        """Levenberg-Marquardt on the variable-projection residual (coefficients re-solved at
        every parameter vector), finite-difference Jacobian, three damping trials per step."""
        n = len(start)
        p = np.clip(start, bounds[0], bounds[1])
        # Finite-difference steps: 0.05 working px for the foot point, 0.5 % of h, 1 % of α.
        delta = np.array([0.05, 0.05, 0.005, 0.01])
        lam = 1e-2
        sw = np.sqrt(self.weight)
        sp = math.sqrt(self.prior_weight) / HEIGHT_PRIOR[1]
        _, cost_, model = self.fit(p[None])
        cost = float(cost_[0])
        for _ in range(iterations):
            probe = p[None] + np.diag(delta)
            _, _, pm = self.fit(probe)
            # Residuals: sw (y − model) per pixel, then sp (ln h − prior mean).
            jac = (sw[None] * (model - pm) / delta[:, None]).T
            jac = np.vstack([jac, np.eye(n)[2] * sp])
            r = np.append(sw * (self.y - model[0]), sp * (p[2] - self.prior_mean))
            jtj, jtr = jac.T @ jac, jac.T @ r
            trials = []
            for lm in (lam / 10, lam, lam * 10):
                a = jtj + lm * np.diag(np.diag(jtj) + 1e-12)
                try:
                    trials.append(np.clip(p - np.linalg.solve(a, jtr), bounds[0], bounds[1]))
                except np.linalg.LinAlgError:
                    trials.append(p)
            trials = np.array(trials)
            _, tcost, tmodel = self.fit(trials)
            k = int(np.argmin(tcost))
            if tcost[k] < cost:
                improvement = cost - float(tcost[k])
                p, cost, model = trials[k], float(tcost[k]), tmodel[k:k + 1]
                lam = max((lam / 10, lam, lam * 10)[k] / 3, 1e-6)
                if improvement < _CONVERGED * cost:
                    break
            else:
                lam *= 100
                if lam > 1e6:
                    break
        return p


def _const_sse(fitter: _Fitter) -> float:
    """Weighted SSE of the best constant (no flash) under the fitter's weights."""
    w = fitter.weight
    mean = (w * fitter.y).sum() / max(w.sum(), 1e-300)
    return float((w * (fitter.y - mean) ** 2).sum())


def _box_blur(x: np.ndarray, radius: int) -> np.ndarray:
    """Mean over a ``(2 radius + 1)²`` window, edges by reflection (separable cumulative sums)."""
    out = x
    for axis in (0, 1):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (radius + 1, radius)
        c = np.cumsum(np.pad(out, pad, mode="reflect"), axis=axis)
        n = out.shape[axis]
        hi = np.take(c, np.arange(2 * radius + 1, 2 * radius + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        out = (hi - lo) / (2 * radius + 1)
    return out


@dataclass(frozen=True)
class _Fit:
    """The best model and its statistics: ``x, y, height`` in photo pixels; ``alpha`` the lobe's
    GGX alpha; ``r2_flash`` and ``r2_plane`` the shares of the weighted variance of the
    block-averaged image (:func:`_pooled_r2`) the model and the best plane explain; ``depth`` the
    Lambertian falloff's modulation over the photo, ``A (f_max − f_min) / mean model``;
    ``depth_lobe`` the lobe's, likewise."""

    x: float
    y: float
    height: float
    alpha: float
    r2_flash: float
    r2_plane: float
    depth: float
    depth_lobe: float


def _fit(image: np.ndarray) -> _Fit | None:
    """Fit the model to a checked image; None when nothing can be fitted (mostly clipped or black)."""
    work = _downsample(image, _WORK_SIDE)
    if work.w.sum() < 0.25 * work.w.size or float((work.y * work.w).max()) <= 0:
        return None
    long_side = max(work.y.shape)

    # Exhaustive search of the Lambertian falloff on a coarser image: candidate foot points.
    coarse = _pool2(work)
    ratio = work.block / coarse.block  # coarse pixels per working pixel
    c_long = max(coarse.y.shape)
    margin = max(1, round(SEARCH_MARGIN * c_long))
    heights = c_long * np.geomspace(*HEIGHT_RANGE, _N_HEIGHTS)
    sse = _grid_search(coarse, heights, margin)
    order = np.argsort(sse, axis=None)
    h0 = math.log(HEIGHT_PRIOR[0] * long_side)
    a0 = math.log(_ALPHA_START)
    feet: list[tuple[float, float, float]] = []  # distinct grid optima: (x, y, ln h), working px
    for flat in order[:200]:
        k, iy, ix = np.unravel_index(flat, sse.shape)
        foot = ((ix - margin + 0.5) / ratio, (iy - margin + 0.5) / ratio, math.log(heights[k] / ratio))
        if all(math.hypot(foot[0] - f[0], foot[1] - f[1]) > 0.15 * long_side for f in feet):
            feet.append(foot)
            if len(feet) == _GRID_STARTS:
                break
    starts = [np.array([x, y, h0, a0]) for x, y, _ in feet]
    if abs(feet[0][2] - h0) > 0.2:
        # The best foot point at its Lambertian height too: from the prior's height alone the
        # refinement can settle on a higher light whose lobe mimics a steeper falloff.
        starts.append(np.array([feet[0][0], feet[0][1], feet[0][2], a0]))
    # The brightest spot (a highlight, or the falloff's peak on a dark texture) as another start.
    iy, ix = np.unravel_index(int(np.argmax(_box_blur(work.y, 2))), work.y.shape)
    spot = np.array([ix + 0.5, iy + 0.5, h0, a0])
    if all(np.hypot(*(spot[:2] - s[:2])) > 0.05 * long_side for s in starts):
        starts.append(spot)

    fitter = _Fitter(work)
    m = SEARCH_MARGIN * long_side
    bounds = np.array([[-m, -m, math.log(HEIGHT_RANGE[0] * long_side), math.log(_ALPHA_RANGE[0])],
                       [work.y.shape[1] + m, work.y.shape[0] + m, math.log(HEIGHT_RANGE[1] * long_side),
                        math.log(_ALPHA_RANGE[1])]])
    best = None
    for start in starts:
        fitter.weight, fitter.prior_weight = fitter.valid.copy(), 0.0
        p = start
        for _ in range(_ROUNDS):
            _, _, model = fitter.fit(p[None])
            fitter.reweight(model[0])
            p = fitter.refine(p, bounds, _ITERATIONS)
        # Starts are compared relative to a constant under the weights of each one's final model.
        _, _, model = fitter.fit(p[None])
        fitter.reweight(model[0])
        beta, cost, model = fitter.fit(p[None])
        score = float(cost[0]) / max(_const_sse(fitter), 1e-300)
        if best is None or score < best[0]:
            best = (score, p, beta[0], model[0], fitter.weight.copy())
    _, p, beta, model, weight = best
    valid = fitter.valid > 0
    phi = fitter.basis(p[None])[0][:, valid]
    level = max(float(model[valid].mean()), 1e-12)
    r2_flash, r2_plane = _pooled_r2(fitter.y, weight, model, work.y.shape, _POOL)
    s = work.block
    return _Fit(x=float(p[0] * s), y=float(p[1] * s), height=float(math.exp(p[2]) * s), alpha=float(math.exp(p[3])),
                r2_flash=r2_flash, r2_plane=r2_plane, depth=float(beta[0] * np.ptp(phi[0]) / level),
                depth_lobe=float(beta[1] * np.ptp(phi[1]) / level))


def _pooled_r2(y: np.ndarray, w: np.ndarray, model: np.ndarray, shape: tuple[int, int], factor: int) -> tuple[float, float]:
    """Shares of the variance the model and the best plane explain once ``factor × factor``
    blocks are averaged (weighted): texture averages out there, a falloff does not."""
    h, wd = shape[0] // factor, shape[1] // factor
    def pool(a: np.ndarray) -> np.ndarray:
        return a.reshape(shape)[: h * factor, : wd * factor].reshape(h, factor, wd, factor).sum(axis=(1, 3)).ravel()
    wp = pool(w)
    ok = wp > 0
    wp = wp[ok]
    yp = pool(w * y)[ok] / wp
    mp = pool(w * model)[ok] / wp
    if len(yp) < 4:
        return 0.0, 0.0
    mean = (wp * yp).sum() / wp.sum()
    sst = max(float((wp * (yp - mean) ** 2).sum()), 1e-300)
    r2m = 1 - float((wp * (yp - mp) ** 2).sum()) / sst
    yy, xx = np.divmod(np.arange(h * wd), wd)
    basis = np.stack([np.ones(h * wd), xx, yy], 1)[ok]
    sw = np.sqrt(wp)
    coef, *_ = np.linalg.lstsq(basis * sw[:, None], yp * sw, rcond=None)
    r2p = 1 - float((wp * (yp - basis @ coef) ** 2).sum()) / sst
    return r2m, r2p


def _ramp(value: float, lo: float, hi: float) -> float:
    return min(max((value - lo) / (hi - lo), 0.0), 1.0)


def _confidence(fit: _Fit) -> float:
    """Map the fit statistics to [0, 1].

    The flash model must explain a share of the (block-averaged) variance beyond what a plane
    explains (a vignette, a distant lamp, a sky gradient are planes), and show either a
    Lambertian falloff of some depth or, at most :data:`LOBE_ONLY_CONFIDENCE`, a sharp specular
    lobe alone: a glossy or metal surface shows the flash as a highlight at the foot point, but
    then the height comes from the prior only, and a lamp's or the sun's reflection looks the same.
    """
    r2_plane = max(fit.r2_plane, 0.0)
    excess = _ramp(fit.r2_flash - r2_plane, *_EXCESS_RAMP)
    # A falloff whose peak is off to the side leaves a plane little to miss, but then the model
    # must explain nearly everything the plane leaves.
    removed = 1.0 - (1.0 - fit.r2_flash) / max(1.0 - r2_plane, 1e-12)
    flank = _ramp(removed, *_REMOVED_RAMP) * _ramp(fit.r2_flash, *_R2_RAMP)
    diffuse = _ramp(fit.depth, *_DEPTH_RAMP)
    lobe = LOBE_ONLY_CONFIDENCE * _ramp(fit.depth_lobe, *_LOBE_DEPTH_RAMP) * (1.0 - _ramp(fit.alpha, *_LOBE_ALPHA_RAMP))
    return float(min(max(excess, flank), max(diffuse, lobe)))


def estimate_flash(image: np.ndarray, *, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> FlashEstimate | None:
    """Estimate the co-located flash of a photo of a flat surface seen from straight above.

    Args:
        image: ``(H, W, 3)`` float linear RGB in [0, 1], any size (it is downsampled first).
        min_confidence: estimates below this confidence are returned as None.

    Returns:
        A :class:`FlashEstimate` in photo pixels, or None when no co-located flash is found
        (natural or flat lighting, a gradient, a black or mostly clipped photo, fewer than
        :data:`MIN_SIDE` pixels a side; confidence 0, whatever ``min_confidence``) or its
        confidence is below ``min_confidence``.

    Raises:
        ValueError: not an ``(H, W, 3)`` float array, non-finite values
            (among the pixels it samples), or ``min_confidence`` outside [0, 1].

    Accuracy on whole-photo renders of 109 procedural, scanned and des19 materials (the des19
    flash spread and a phone-like one): foot point within ~0.025 of the height (median, 0.08-0.11
    at the 90th percentile), height within 9-16 % (median); a fifth to a third of the flash
    photos come out None, and ~4 % of naturally lit ones as a flash.
    """
    if not 0.0 <= float(min_confidence) <= 1.0:
        raise ValueError(f"estimate_flash: min_confidence must be in [0, 1], got {min_confidence}")
    image = _check_image(image)
    if min(image.shape[:2]) < MIN_SIDE:
        # Too few pixels to tell a falloff from texture: "light unknown", as for any photo
        # without a flash found (capture runs such photos all the same).
        return None
    fit = _fit(image)
    if fit is None:
        return None
    conf = _confidence(fit)
    if conf <= 0 or conf < min_confidence:
        return None
    return FlashEstimate(x=fit.x, y=fit.y, height=fit.height, confidence=conf)
