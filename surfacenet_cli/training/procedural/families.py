"""Structural families of procedural materials.

Each family is a pure function ``(rng, size) -> Layer`` that draws its own parameters from
``rng``. A :class:`Layer` holds diffuse, specular, roughness and a *physical* height (in units of
the texture's width, so that a slope of 1 is 45°); normals are derived later from the final
height, after layers are mixed, so they always agree with it.

Physical plausibility, shared by all families:

- dielectrics: grey specular F0 in 0.02–0.08 (:data:`~.palettes.DIELECTRIC_F0`), natural albedo
  palettes (:mod:`.palettes`);
- metals: coloured F0 from measured tables, diffuse near black (< 0.02);
- roughness follows the structure: mortar, grout, cracks and gaps are rougher than what they
  separate; worn tops are smoother; scratches and tarnish change it locally.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .noise import blur, fbm, grid_uv, normalize01, ridged, smoothstep, value_noise, voronoi, warp
from .palettes import pick_colour, pick_metal

__all__ = ["Layer", "FamilyFn", "FAMILY_FUNCTIONS", "FAMILY_DESCRIPTIONS", "FAMILY_METAL", "mix_layers"]

_F32 = np.float32


@dataclass(frozen=True)
class Layer:
    """Maps of one material before normals are derived.

    Attributes:
        diffuse: ``(H, W, 3)`` float32 linear albedo.
        specular: ``(H, W, 3)`` float32 linear F0.
        roughness: ``(H, W)`` float32 perceptual roughness.
        height: ``(H, W)`` float32 height in units of the texture width.
    """

    diffuse: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    height: np.ndarray


FamilyFn = Callable[[np.random.Generator, int], Layer]


# ---------------------------------------------------------------------------------------------
# helpers


def _grey(value: float | np.ndarray, size: int) -> np.ndarray:
    """Dielectric specular map ``(H, W, 3)`` from a scalar or an ``(H, W)`` field."""
    v = np.broadcast_to(np.asarray(value, dtype=_F32), (size, size))
    return np.repeat(np.clip(v, 0.02, 0.08)[..., None], 3, axis=2).astype(_F32)


def _f0(rng: np.random.Generator, lo: float = 0.03, hi: float = 0.055) -> float:
    return float(rng.uniform(lo, hi))


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``a + t (b - a)``; ``t`` is ``(H, W)`` and broadcast over colour channels."""
    if a.ndim == 3 or b.ndim == 3:
        t = t[..., None]
    return (a + t * (b - a)).astype(_F32)


def _colour_field(colour: np.ndarray, variation: np.ndarray, amount: float) -> np.ndarray:
    """``(H, W, 3)``: ``colour`` modulated in brightness by ``exp(amount * variation)``."""
    return (colour[None, None, :] * np.exp(amount * variation)[..., None]).astype(_F32)


def _per_cell(rng: np.random.Generator, ids: np.ndarray, count: int, *shape: int) -> np.ndarray:
    """Random values in [0, 1) per cell id: ``(H, W, *shape)`` float32."""
    table = rng.random((count, *shape), dtype=_F32)
    return table[ids]


def _palette_mix(rng: np.random.Generator, palette: str, ids: np.ndarray, count: int,
                 spread: float = 0.15) -> np.ndarray:
    """Per-cell colours ``(H, W, 3)``: each cell a jittered pick from ``palette``."""
    table = np.stack([pick_colour(rng, palette, spread) for _ in range(min(count, 64))])
    return table[rng.integers(len(table), size=count)][ids]


def _scratches(rng: np.random.Generator, size: int, density: float, directions: int,
               spread: float) -> np.ndarray:
    """``(H, W)`` float32 in [0, 1]: thin straight scratches of finite length.

    Each direction is a family of parallel lines (angle jittered by ``spread`` radians) placed
    at random across the texture; each line exists only along a random segment.
    """
    ys, xs = np.mgrid[0:size, 0:size].astype(_F32)
    out = np.zeros((size, size), dtype=_F32)
    n_lines = int(size * 1.5) + 4
    base_angle = rng.uniform(0, np.pi)
    for _ in range(directions):
        theta = base_angle + rng.normal(0, spread)
        c, s = np.cos(theta), np.sin(theta)
        across = xs * c + ys * s + size * 0.75
        along = -xs * s + ys * c
        strength = (rng.random(n_lines, dtype=_F32) < density) * rng.uniform(0.15, 1.0, n_lines).astype(_F32)
        start = rng.uniform(-size, size, n_lines).astype(_F32)
        length = rng.exponential(size * 0.25, n_lines).astype(_F32)
        i = np.floor(across).astype(np.intp)
        f = across - i
        i = np.clip(i, 0, n_lines - 2)
        # 1-pixel-wide lines with an anti-aliased profile.
        prof = strength[i] * (1 - f) * ((along - start[i]) % (2 * size) < length[i])
        prof += strength[i + 1] * f * ((along - start[i + 1]) % (2 * size) < length[i + 1])
        out = np.maximum(out, prof)
    return out


def _brick_grid(rng: np.random.Generator, size: int, rows: int, cols: int, offsets: np.ndarray,
                wobble: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A running-bond grid: ``(ids, edge_px, fu, fv)``, each ``(H, W)``.

    ``edge_px`` is the distance in pixels to the nearest joint; ``fu``/``fv`` the position inside
    the unit (0..1); ``wobble`` the amplitude (texture units) of a warp making joints irregular.
    """
    u, v = grid_uv(size)
    u = np.broadcast_to(u, (size, size)).astype(_F32)
    v = np.broadcast_to(v, (size, size)).astype(_F32)
    if wobble > 0:
        u = u + wobble * fbm(rng, size, 4, 3)
        v = v + wobble * fbm(rng, size, 4, 3)
    vv = v * rows
    r = np.floor(vv).astype(np.intp)
    fv = vv - r
    r = r % rows
    uu = u * cols + offsets[r]
    c = np.floor(uu).astype(np.intp)
    fu = uu - c
    c = c % cols
    ex = np.minimum(fu, 1 - fu) * size / cols
    ey = np.minimum(fv, 1 - fv) * size / rows
    return (r * cols + c), np.minimum(ex, ey).astype(_F32), fu.astype(_F32), fv.astype(_F32)


def _warp_field(rng: np.random.Generator, size: int, amplitude: float,
                cells: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth domain warp ``(du, dv)`` (texture units, each ``(H, W)``) of noise with ``cells``.

    The amplitude is capped so that the warp's slope stays well below 1: a steeper warp folds
    the domain over itself and breaks cells into slivers and islands.
    """
    amplitude = min(amplitude, 0.035 / cells)
    return amplitude * fbm(rng, size, cells, 2), amplitude * fbm(rng, size, cells, 2)


def _cracks(rng: np.random.Generator, size: int, cells: int, width: float) -> np.ndarray:
    """``(H, W)`` in [0, 1]: 1 inside a network of irregular cracks of about ``width`` (cell units)."""
    du, dv = _warp_field(rng, size, 0.35 / cells, 3)
    vor = voronoi(rng, size, cells, 0.9, du, dv)
    w = width * np.exp(0.5 * fbm(rng, size, 6, 3))
    return 1.0 - smoothstep(0.4 * w, w, vor.edge)


# ---------------------------------------------------------------------------------------------
# families


def bricks(rng: np.random.Generator, size: int) -> Layer:
    """Bricks in running, random or stack bond, with recessed rough mortar and chipped edges."""
    rows = int(rng.integers(3, 15))
    cols = max(1, round(rows / rng.uniform(1.8, 3.2)))
    bond = rng.random()
    if bond < 0.6:
        offsets = (np.arange(rows) % 2) * 0.5
    elif bond < 0.85:
        offsets = rng.random(rows)
    else:
        offsets = np.zeros(rows)
    ids, edge, _, _ = _brick_grid(rng, size, rows, cols, offsets, rng.uniform(0.0, 0.004))
    n = rows * cols
    mortar_px = rng.uniform(0.05, 0.14) * size / rows
    edge = edge + fbm(rng, size, 24, 3) * mortar_px * 0.35
    brick = smoothstep(mortar_px * 0.5 - 0.6, mortar_px * 0.5 + 0.6, edge)
    bevel = smoothstep(mortar_px * 0.5, mortar_px * 0.5 + rng.uniform(1.0, 4.0) * size / 256, edge)

    base_a, base_b = pick_colour(rng, "brick", 0.12), pick_colour(rng, "brick", 0.12)
    t = _per_cell(rng, ids, n) * rng.uniform(0.2, 1.0)
    shade = np.exp(rng.uniform(0.08, 0.25) * (_per_cell(rng, ids, n) - 0.5) * 2)
    surf = fbm(rng, size, 16, 5)
    brick_col = _lerp(np.broadcast_to(base_a, (size, size, 3)), np.broadcast_to(base_b, (size, size, 3)), t)
    brick_col = brick_col * (shade * np.exp(0.1 * surf))[..., None]
    mortar_col = _colour_field(pick_colour(rng, "mortar", 0.1), fbm(rng, size, 32, 3), 0.08)

    depth = rng.uniform(0.004, 0.012)
    pits = smoothstep(1.2, 2.2, fbm(rng, size, 48, 2))
    h_brick = bevel * (1.0 + 0.05 * (_per_cell(rng, ids, n) - 0.5)) + 0.06 * surf - 0.25 * pits
    h_mortar = 0.08 * fbm(rng, size, 64, 2)
    height = depth * _lerp(h_mortar, h_brick, brick)

    diffuse = _lerp(mortar_col, brick_col * (1 - 0.4 * pits)[..., None], brick)
    rough_brick = rng.uniform(0.5, 0.8)
    rough_mortar = max(rough_brick + 0.12, rng.uniform(0.85, 1.0))  # sandy mortar is always rougher
    rough = _lerp(rough_mortar + 0.03 * fbm(rng, size, 32, 2), rough_brick + 0.04 * surf + 0.1 * pits, brick)
    spec = _grey(_lerp(np.full((size, size), 0.03, _F32), np.full((size, size), _f0(rng), _F32), brick), size)
    return Layer(diffuse, spec, rough, height)


def tiles(rng: np.random.Generator, size: int) -> Layer:
    """Glazed ceramic tiles (square or subway) with rough grout, cushion edges and slight tilt."""
    subway = rng.random() < 0.35
    cols = int(rng.choice([1, 2, 2, 3, 4, 4, 6, 8]))
    rows = cols * 2 if subway else cols
    offsets = (np.arange(rows) % 2) * 0.5 if subway and rng.random() < 0.7 else np.zeros(rows)
    ids, edge, fu, fv = _brick_grid(rng, size, rows, cols, offsets, 0.0)
    n = rows * cols
    grout_px = rng.uniform(0.02, 0.06) * size / rows
    tile = smoothstep(grout_px * 0.5 - 0.5, grout_px * 0.5 + 0.5, edge)
    cushion = smoothstep(grout_px * 0.5, grout_px * 0.5 + rng.uniform(2, 8) * size / 256, edge)

    col_a = pick_colour(rng, "tile", 0.08)
    col_b = pick_colour(rng, "tile", 0.08) if rng.random() < 0.3 else col_a
    pattern = _per_cell(rng, ids, n) < rng.uniform(0.3, 0.7)
    per_tile = np.exp(0.06 * (_per_cell(rng, ids, n) - 0.5))
    glaze = fbm(rng, size, 8, 4)
    tile_col = np.where(pattern[..., None], col_b, col_a) * (per_tile * np.exp(0.04 * glaze))[..., None]
    grout_col = _colour_field(pick_colour(rng, "mortar", 0.15), fbm(rng, size, 48, 2), 0.1)

    depth = rng.uniform(0.002, 0.006)
    tilt = 0.15 * ((_per_cell(rng, ids, n) - 0.5) * (fu - 0.5) + (_per_cell(rng, ids, n) - 0.5) * (fv - 0.5))
    height = depth * _lerp(0.05 * fbm(rng, size, 64, 2) - 0.2, cushion + tilt + 0.01 * glaze, tile)
    diffuse = _lerp(grout_col, tile_col.astype(_F32), tile)
    rough_tile = rng.uniform(0.05, 0.35) + 0.03 * glaze
    rough = _lerp(rng.uniform(0.75, 0.95) + 0.03 * fbm(rng, size, 32, 2), rough_tile, tile)
    spec = _grey(_lerp(np.full((size, size), 0.035, _F32), np.full((size, size), _f0(rng, 0.045, 0.065), _F32), tile), size)
    return Layer(diffuse, spec, rough, height)


def planks(rng: np.random.Generator, size: int) -> Layer:
    """Wooden boards with growth rings, fibres, occasional knots, gaps and a varnished or raw finish."""
    rows = int(rng.integers(2, 9))
    cols = max(1, round(rows / rng.uniform(2.5, 8.0)))  # boards 2.5-8 times longer than wide
    offsets = rng.random(rows)
    ids, edge, fu, fv = _brick_grid(rng, size, rows, cols, offsets, 0.0)
    n = rows * cols
    gap_px = rng.uniform(0.4, 1.6) * size / 256
    board = smoothstep(gap_px - 0.5, gap_px + 0.5, edge)

    ring_freq = rng.uniform(3.0, 12.0)
    # Rings: a sawtooth across the board, bent by noise stretched along the grain.
    bend = fbm(rng, size, (rows * 6, 2), 4) * rng.uniform(0.3, 1.5)
    phase = _per_cell(rng, ids, n) * 10.0
    coord = fv * ring_freq + bend + phase
    ys, xs = np.mgrid[0:size, 0:size].astype(_F32) / size
    for _ in range(int(rng.integers(0, 3))):
        ky, kx, kr = rng.random(), rng.random(), rng.uniform(0.02, 0.06)
        dx = (xs - kx + 0.5) % 1.0 - 0.5  # wrapped distances: knots tile too
        dy = (ys - ky + 0.5) % 1.0 - 0.5
        d2 = (dx / 1.5) ** 2 + dy**2
        coord = coord + rng.uniform(1.0, 3.0) * np.exp(-d2 / (kr * kr))
    g = coord - np.floor(coord)
    late = smoothstep(0.55, 0.95, g) * (1 - smoothstep(0.95, 1.0, g))
    fibres = value_noise(rng, size, (size // 2, 6)) + 0.5 * value_noise(rng, size, (size // 4, 3))

    light = pick_colour(rng, "wood", 0.1)
    other = pick_colour(rng, "wood", 0.1)
    dark = light * rng.uniform(0.35, 0.65) * np.array([1.0, 0.88, 0.8], _F32)
    # Boards differ: a per-board blend towards a second wood tone and a brightness change.
    board_mix = _per_cell(rng, ids, n) * rng.uniform(0.0, 0.6)
    per_board = np.exp(rng.uniform(0.1, 0.45) * (_per_cell(rng, ids, n) - 0.5))
    grain = np.clip(late * rng.uniform(0.6, 1.0) + 0.35 * fibres + 0.15 * bend / 1.5, 0, 1)
    wood = _lerp(np.broadcast_to(light, (size, size, 3)), np.broadcast_to(dark, (size, size, 3)), grain)
    wood = _lerp(wood, wood * (other / light), board_mix) * per_board[..., None]
    gap_col = light * 0.15

    varnished = rng.random() < 0.5
    depth = rng.uniform(0.002, 0.006)
    cup = 0.3 * (1 - (2 * fv - 1) ** 2)
    grain_h = (0.15 if not varnished else 0.05) * late + 0.05 * fibres
    height = depth * _lerp(np.full((size, size), -0.8, _F32), cup + grain_h, board)
    diffuse = _lerp(np.broadcast_to(gap_col, (size, size, 3)), wood, board)
    wear = smoothstep(-0.5, 1.5, fbm(rng, size, 3, 3))
    base_r = rng.uniform(0.12, 0.35) if varnished else rng.uniform(0.55, 0.8)
    rough = base_r + 0.08 * late + 0.04 * fibres + (0.25 if varnished else -0.1) * wear * rng.uniform(0, 1)
    rough = _lerp(np.full((size, size), 0.95, _F32), rough, board)
    spec = _grey(_f0(rng, 0.04, 0.055) if varnished else _f0(rng, 0.03, 0.045), size)
    return Layer(diffuse, spec, rough, height)


def stones(rng: np.random.Generator, size: int) -> Layer:
    """Cobbles (domed) or flagstones (flat, tilted) from warped Voronoi cells, with sandy joints."""
    cells = int(rng.integers(2, 11))
    du, dv = _warp_field(rng, size, 0.25 / cells, 4)
    vor = voronoi(rng, size, cells, rng.uniform(0.7, 1.0), du, dv)
    n = cells * cells
    gap = rng.uniform(0.03, 0.1)
    edge = vor.edge + 0.3 * gap * fbm(rng, size, 16, 3)  # irregular joints, never holes in stones
    stone = smoothstep(gap, gap + 0.03, edge)
    flag = rng.random() < 0.35
    if flag:
        dome = smoothstep(gap, gap + 0.06, edge) * (0.6 + 0.4 * _per_cell(rng, vor.cell, n))
    else:
        dome = np.sqrt(np.clip((edge - gap) / rng.uniform(0.2, 0.4), 0, 1))
    surf = fbm(rng, size, 12, 5)
    stone_col = _palette_mix(rng, "stone", vor.cell, n, 0.15) * np.exp(0.12 * surf)[..., None]
    joint_col = _colour_field(pick_colour(rng, rng.choice(["soil", "mortar"]), 0.12), fbm(rng, size, 48, 3), 0.15)
    depth = rng.uniform(0.008, 0.025)
    height = depth * _lerp(0.05 * fbm(rng, size, 64, 2), dome + 0.06 * surf, stone)
    diffuse = _lerp(joint_col, stone_col.astype(_F32), stone)
    rough_stone = rng.uniform(0.45, 0.75) - rng.uniform(0.0, 0.2) * dome + 0.05 * surf
    rough = _lerp(np.full((size, size), rng.uniform(0.85, 1.0), _F32), rough_stone, stone)
    spec = _grey(_lerp(np.full((size, size), 0.03, _F32), np.full((size, size), _f0(rng), _F32), stone), size)
    return Layer(diffuse, spec, rough, height)


def plaster(rng: np.random.Generator, size: int) -> Layer:
    """Plaster, stucco or cast concrete: multi-scale relief, air holes, stains and streaks."""
    kind = rng.choice(["concrete", "stucco", "render"])
    relief = fbm(rng, size, rng.uniform(4, 12), 6, rng.uniform(0.45, 0.65))
    if kind == "stucco":
        blobs = fbm(rng, size, rng.uniform(10, 24), 3)
        relief = 0.4 * relief + np.minimum(blobs, rng.uniform(0.3, 1.0))  # trowelled flat tops
        depth = rng.uniform(0.004, 0.01)
    elif kind == "render":
        relief = 0.5 * relief + 0.8 * fbm(rng, size, 64, 2)
        depth = rng.uniform(0.002, 0.006)
    else:
        depth = rng.uniform(0.0008, 0.003)
    holes_cells = int(rng.integers(20, 60))
    vor = voronoi(rng, size, holes_cells, 1.0)
    radius = rng.uniform(0.05, 0.2) * (_per_cell(rng, vor.cell, holes_cells**2) < rng.uniform(0.05, 0.4))
    hole = 1 - smoothstep(radius * 0.6, radius + 1e-3, vor.f1)
    hole = hole * (radius > 0)
    height = depth * (relief / 3.0) - depth * 0.8 * hole

    base = pick_colour(rng, "concrete", 0.15)
    stains = fbm(rng, size, 3, 4)
    streaks = fbm(rng, size, (2, 24), 3) if rng.random() < 0.4 else np.zeros((size, size), _F32)
    diffuse = _colour_field(base, 0.12 * stains + 0.08 * streaks + 0.04 * relief, 1.0)
    diffuse = diffuse * (1 - 0.5 * hole)[..., None]
    rough = rng.uniform(0.7, 0.95) + 0.05 * relief / 3 + 0.05 * stains
    spec = _grey(_f0(rng, 0.025, 0.045), size)
    return Layer(diffuse, spec, rough, height)


def brushed_metal(rng: np.random.Generator, size: int) -> Layer:
    """Brushed or polished metal with scratches that change its roughness and a faint tarnish."""
    _, f0 = pick_metal(rng)
    brushed = rng.random() < 0.7
    streak = value_noise(rng, size, (size, int(rng.integers(2, 8)))) * 2
    streak += value_noise(rng, size, (size // 2, 2)) if brushed else 0
    if not brushed:
        streak *= 0.1
    scratch = _scratches(rng, size, rng.uniform(0.002, 0.04), int(rng.integers(1, 4)), rng.uniform(0.05, 0.8))
    depth = rng.uniform(0.0005, 0.002)
    height = depth * (0.3 * streak - scratch)
    base_r = rng.uniform(0.15, 0.45) if brushed else rng.uniform(0.05, 0.25)
    sign = 1.0 if rng.random() < 0.7 else -1.0
    tarnish = smoothstep(0.5, 2.0, fbm(rng, size, 3, 4)) * rng.uniform(0, 0.6)
    rough = base_r + 0.05 * streak + sign * rng.uniform(0.1, 0.3) * scratch + 0.2 * tarnish
    spec = f0[None, None, :] * (1 + 0.04 * streak - 0.35 * tarnish)[..., None]
    diffuse = np.broadcast_to(f0 * rng.uniform(0.0, 0.02), (size, size, 3)).astype(_F32)
    return Layer(diffuse, spec.astype(_F32), rough, height)


def hammered_metal(rng: np.random.Generator, size: int) -> Layer:
    """Hammered or dented metal: Voronoi dimples at two scales, polished, with patina patches."""
    _, f0 = pick_metal(rng, ("copper", "brass", "iron", "aluminium", "silver", "gold", "nickel", "chromium"))
    cells = int(rng.integers(5, 16))
    vor = voronoi(rng, size, cells, rng.uniform(0.6, 1.0))
    dents = vor.f1**2
    if rng.random() < 0.5:
        vor2 = voronoi(rng, size, cells * 2 + 3, 1.0)
        dents = dents + 0.3 * vor2.f1**2
    dents = normalize01(dents)
    depth = rng.uniform(0.004, 0.012) * 6 / cells
    height = depth * (dents + 0.03 * fbm(rng, size, 32, 3))
    patina = smoothstep(0.3, 1.8, fbm(rng, size, 4, 4)) * rng.uniform(0.0, 0.7)
    rough = rng.uniform(0.08, 0.35) + 0.1 * dents + 0.3 * patina + 0.03 * fbm(rng, size, 24, 3)
    spec = f0[None, None, :] * (1 - 0.45 * patina)[..., None]
    diffuse = np.broadcast_to(f0 * rng.uniform(0.0, 0.02), (size, size, 3)).astype(_F32)
    return Layer(diffuse, spec.astype(_F32), rough, height)


def fabric(rng: np.random.Generator, size: int) -> Layer:
    """Woven cloth (plain, twill or basket weave) with round threads, fibres and slub."""
    threads = int(rng.integers(12, 40)) * 2
    u, v = grid_uv(size)
    wob = 0.15 / threads
    uu = (u + wob * fbm(rng, size, 3, 3)) * threads
    vv = (v + wob * fbm(rng, size, 3, 3)) * threads
    i = np.floor(uu).astype(np.intp)
    j = np.floor(vv).astype(np.intp)
    fu = uu - i
    fv = vv - j
    weave = rng.choice(["plain", "twill", "basket"])
    if weave == "plain":
        warp_top = (i + j) % 2 == 0
    elif weave == "twill":
        period = int(rng.choice([3, 4]))
        warp_top = (i + j) % period < period // 2
    else:
        warp_top = (i // 2 + j // 2) % 2 == 0
    gap = rng.uniform(0.05, 0.25)
    prof_u = np.sqrt(np.clip(1 - ((2 * fu - 1) / (1 - gap)) ** 2, 0, 1))  # across a warp thread
    prof_v = np.sqrt(np.clip(1 - ((2 * fv - 1) / (1 - gap)) ** 2, 0, 1))  # across a weft thread
    arch_v = np.sin(np.pi * fv)
    arch_u = np.sin(np.pi * fu)
    h_warp = prof_u * (0.5 + 0.5 * arch_v)
    h_weft = prof_v * (0.5 + 0.5 * arch_u)
    height01 = np.where(warp_top, np.maximum(h_warp, 0.6 * h_weft), np.maximum(h_weft, 0.6 * h_warp))
    fib_warp = value_noise(rng, size, (6, size // 2))  # streaks along v
    fib_weft = value_noise(rng, size, (size // 2, 6))  # streaks along u
    fib = np.where(warp_top, fib_warp, fib_weft)
    slub = fbm(rng, size, (threads // 2, 3), 2) if rng.random() < 0.5 else np.zeros((size, size), _F32)

    col_warp = pick_colour(rng, "fabric", 0.15)
    col_weft = pick_colour(rng, "fabric", 0.15) if rng.random() < 0.4 else col_warp * rng.uniform(0.8, 1.1)
    col = np.where(warp_top[..., None], col_warp, col_weft)
    shade = np.exp(0.25 * fib + 0.08 * slub) * (0.65 + 0.35 * height01)
    diffuse = (col * shade[..., None]).astype(_F32)
    depth = rng.uniform(0.6, 1.2) / threads * 0.5
    height = depth * (height01 + 0.05 * fib)
    rough = rng.uniform(0.6, 0.95) + 0.05 * fib - 0.05 * height01
    spec = _grey(_f0(rng, 0.025, 0.045), size)
    if rng.random() < 0.15:  # resin-coated weave (carbon fibre, laminates): glossy, flattened
        rough = rng.uniform(0.08, 0.3) + 0.02 * fib
        spec = _grey(_f0(rng, 0.045, 0.06), size)
        height = height * rng.uniform(0.1, 0.4)
    return Layer(diffuse, spec, rough, height.astype(_F32))


def leather(rng: np.random.Generator, size: int) -> Layer:
    """Leather or other cellular skin: small warped cells with creases, wrinkles and glossy tops."""
    cells = int(rng.integers(14, 44))
    du, dv = _warp_field(rng, size, 0.3 / cells, 8)
    vor = voronoi(rng, size, cells, 1.0, du, dv)
    w = rng.uniform(0.04, 0.15)
    cell_top = smoothstep(0.0, w, vor.edge)
    dome = np.sqrt(np.clip(vor.edge / 0.4, 0, 1))
    wrinkles = ridged(rng, size, rng.uniform(2, 6), 3) if rng.random() < 0.6 else np.zeros((size, size), _F32)
    fine = fbm(rng, size, 64, 2)
    depth = rng.uniform(3.0, 8.0) / cells * 0.004 * 10
    height = depth * (0.6 * cell_top + 0.3 * dome - 0.4 * wrinkles + 0.04 * fine)
    base = pick_colour(rng, "leather", 0.15)
    tone = fbm(rng, size, 4, 3)
    diffuse = _colour_field(base, 0.1 * tone + 0.3 * (cell_top - 1) - 0.2 * wrinkles, 1.0)
    rough = rng.uniform(0.3, 0.7) + 0.15 * (1 - cell_top) + 0.1 * wrinkles + 0.03 * fine
    spec = _grey(_f0(rng, 0.035, 0.06), size)
    return Layer(diffuse, spec, rough, height.astype(_F32))


def cracked_ground(rng: np.random.Generator, size: int) -> Layer:
    """Dried mud or cracked earth: curled plates between deep dark cracks, finer secondary cracks."""
    cells = int(rng.integers(3, 9))
    du, dv = _warp_field(rng, size, 0.35 / cells, 3)
    vor = voronoi(rng, size, cells, 0.9, du, dv)
    width = rng.uniform(0.015, 0.05) * np.exp(0.4 * fbm(rng, size, 6, 3))
    crack = 1 - smoothstep(0.4 * width, width, vor.edge)
    fine = _cracks(rng, size, cells * 3, rng.uniform(0.01, 0.03)) * smoothstep(-0.3, 0.5, fbm(rng, size, 4, 3))
    curl = smoothstep(0.0, 0.3, vor.edge)
    surf = fbm(rng, size, 16, 5)
    depth = rng.uniform(0.006, 0.02)
    height = depth * (0.25 * (1 - curl) + 0.1 * surf - crack - 0.3 * fine)
    base = pick_colour(rng, "soil", 0.15)
    diffuse = _colour_field(base, 0.12 * fbm(rng, size, 4, 4) + 0.06 * surf, 1.0)
    diffuse = diffuse * (1 - 0.7 * crack - 0.3 * fine)[..., None]
    rough = rng.uniform(0.75, 0.95) + 0.05 * surf + 0.1 * crack
    spec = _grey(_f0(rng, 0.025, 0.04), size)
    return Layer(diffuse, spec, rough, height.astype(_F32))


def asphalt(rng: np.random.Generator, size: int) -> Layer:
    """Asphalt: dark binder with exposed aggregate stones, weathering, optional cracks."""
    cells = int(rng.integers(30, 80)) * size // 256 or 8
    vor = voronoi(rng, size, cells, 1.0)
    n = cells * cells
    exposed = _per_cell(rng, vor.cell, n) < rng.uniform(0.35, 0.8)
    stone = smoothstep(0.05, 0.15, vor.edge) * exposed
    dome = np.sqrt(np.clip(vor.edge / 0.4, 0, 1)) * stone
    binder = pick_colour(rng, "asphalt", 0.1)
    stone_col = _palette_mix(rng, "aggregate", vor.cell, n, 0.25)
    weather = rng.uniform(0.0, 0.6)
    binder_col = binder + weather * (np.array([0.12, 0.12, 0.115], _F32) - binder)
    diffuse = _lerp(_colour_field(binder_col, fbm(rng, size, 8, 3), 0.1), stone_col.astype(_F32),
                    stone * rng.uniform(0.4, 0.9))
    depth = rng.uniform(0.002, 0.006)
    height = depth * (0.7 * dome + 0.1 * fbm(rng, size, 64, 2))
    rough = rng.uniform(0.75, 0.95) - 0.15 * stone + 0.03 * fbm(rng, size, 32, 2)
    if rng.random() < 0.4:
        crack = _cracks(rng, size, int(rng.integers(2, 5)), rng.uniform(0.01, 0.03))
        height = height - depth * 1.5 * crack
        diffuse = diffuse * (1 - 0.6 * crack)[..., None]
    spec = _grey(_f0(rng, 0.03, 0.045), size)
    return Layer(diffuse.astype(_F32), spec, rough, height.astype(_F32))


def terrazzo(rng: np.random.Generator, size: int) -> Layer:
    """Polished terrazzo or speckled stone: chips at two scales in a cement matrix, low roughness."""
    base = pick_colour(rng, "terrazzo_base", 0.1)
    diffuse = _colour_field(base, fbm(rng, size, 16, 3), 0.05)
    height = np.zeros((size, size), _F32)
    for cells, density in ((int(rng.integers(6, 16)), rng.uniform(0.3, 0.9)),
                           (int(rng.integers(24, 60)), rng.uniform(0.2, 0.7))):
        du, dv = _warp_field(rng, size, 0.2 / cells, 8)
        vor = voronoi(rng, size, cells, 1.0, du, dv)
        n = cells * cells
        gap = rng.uniform(0.03, 0.15)
        chip = smoothstep(gap, gap + 0.03, vor.edge) * (_per_cell(rng, vor.cell, n) < density)
        chip_col = _palette_mix(rng, "chips", vor.cell, n, 0.15)
        diffuse = _lerp(diffuse, chip_col.astype(_F32), chip)
        height = height + 0.1 * chip
    pits = smoothstep(1.8, 2.6, fbm(rng, size, 64, 2))
    depth = rng.uniform(0.0005, 0.002)
    height = depth * (height - pits)
    rough = rng.uniform(0.05, 0.3) + 0.03 * fbm(rng, size, 8, 3) + 0.4 * pits
    spec = _grey(_f0(rng, 0.04, 0.06), size)
    return Layer(diffuse.astype(_F32), spec, rough, height.astype(_F32))


def painted(rng: np.random.Generator, size: int) -> Layer:
    """Paint over wood, plaster, bricks or metal, peeling or chipped, with rust under peeled metal."""
    substrate_name = str(rng.choice(["planks", "plaster", "bricks", "metal"]))
    if substrate_name == "metal":
        sub = (brushed_metal if rng.random() < 0.5 else hammered_metal)(rng, size)
        rust_mask = smoothstep(-0.5, 0.8, fbm(rng, size, 6, 4)) * rng.uniform(0.3, 1.0)
        rust_col = _colour_field(pick_colour(rng, "rust", 0.15), fbm(rng, size, 24, 4), 0.25)
        sub = mix_layers(sub, Layer(rust_col, _grey(0.035, size), 0.85 + 0.1 * fbm(rng, size, 16, 2),
                                    sub.height + 0.001 * fbm(rng, size, 48, 3)), rust_mask)
    else:
        sub = FAMILY_FUNCTIONS[substrate_name](rng, size)
    colour = pick_colour(rng, "paint", 0.1)
    n_peel = fbm(rng, size, rng.uniform(2, 6), 5, 0.6)
    n_peel = warp(n_peel, 8 * fbm(rng, size, 4, 2), 8 * fbm(rng, size, 4, 2))
    threshold = rng.uniform(-1.2, 0.6)
    paint = smoothstep(threshold - 0.03, threshold + 0.03, n_peel)
    if rng.random() < 0.3:
        paint = paint * (1 - _cracks(rng, size, int(rng.integers(6, 16)), 0.03))
    thickness = rng.uniform(0.0005, 0.0025)
    rim = 4 * paint * (1 - paint)
    follow = blur(sub.height, 1.5)
    height = _lerp(sub.height, follow + thickness * (1 + 0.5 * rim), paint)
    paint_col = _colour_field(colour, fbm(rng, size, 6, 3), 0.06)
    if rng.random() < 0.4:  # chalky, faded paint
        paint_col = paint_col * rng.uniform(0.7, 1.0) + rng.uniform(0.0, 0.1)
    paint_layer = Layer(paint_col.astype(_F32), _grey(_f0(rng, 0.04, 0.055), size),
                        rng.uniform(0.2, 0.65) + 0.04 * fbm(rng, size, 16, 2) + 0.2 * rim, height)
    out = mix_layers(sub, paint_layer, paint)
    return Layer(out.diffuse, out.specular, out.roughness, height)


def _motif(rng: np.random.Generator, size: int) -> np.ndarray:
    """``(H, W)`` periodic relief motif in [0, 1]: dots, tread-plate lenses, ribs, waffle grid,
    wave ornaments or organic blobs (integer frequencies, so it tiles)."""
    u, v = grid_uv(size)
    kind = rng.choice(["dots", "lenses", "ribs", "waffle", "ornament", "blobs"])
    k = int(rng.integers(3, 14))
    fu = (u * k) % 1.0 - 0.5
    fv = (v * k) % 1.0 - 0.5
    if kind == "dots":
        field = 1.0 - np.sqrt(fu**2 + fv**2) / rng.uniform(0.25, 0.48)
    elif kind == "lenses":
        # Tread plate: elongated lenses, alternate ones turned by 90 degrees.
        flip = ((np.floor(u * k) + np.floor(v * k)) % 2).astype(bool)
        a, b = np.where(flip, fu, fv), np.where(flip, fv, fu)
        field = 1.0 - np.sqrt((a / rng.uniform(0.3, 0.45)) ** 2 + (b / rng.uniform(0.08, 0.15)) ** 2)
    elif kind == "ribs":
        field = np.broadcast_to(np.cos(2 * np.pi * k * u), (size, size)) * 0.5
    elif kind == "waffle":
        field = np.maximum(np.abs(fu), np.abs(fv)) * 2 - rng.uniform(0.5, 0.85)
    elif kind == "ornament":
        a, b, c = (int(x) for x in rng.integers(1, 6, size=3))
        field = (np.cos(2 * np.pi * (a * u + b * v)) + np.cos(2 * np.pi * (b * u - a * v))
                 + 0.6 * np.cos(2 * np.pi * c * (u + v)) * np.cos(2 * np.pi * c * (u - v))) / 2.6
    else:
        field = fbm(rng, size, rng.uniform(3, 8), 3) * 0.4
    bevel = rng.uniform(0.03, 0.25)
    return smoothstep(-bevel, bevel, np.asarray(field, _F32))


def embossed(rng: np.random.Generator, size: int) -> Layer:
    """Embossed or cast relief (dots, tread plate, ribs, grids, ornaments) in metal or plastic,
    with dark, rough residue in the recesses."""
    motif = _motif(rng, size)
    perforated = rng.random() < 0.2  # grates, lace, punched sheet: recesses are holes
    depth = rng.uniform(0.004, 0.02)
    height = depth * (motif + 0.02 * fbm(rng, size, 32, 3))
    recess = 1.0 - motif
    residue = recess * smoothstep(-1.0, 1.0, fbm(rng, size, 6, 3)) * rng.uniform(0.3, 1.0)
    if rng.random() < 0.5:
        _, f0 = pick_metal(rng, ("brass", "gold", "copper", "iron", "aluminium", "nickel", "chromium"))
        rough = rng.uniform(0.12, 0.45) + 0.04 * fbm(rng, size, 24, 3)
        base = Layer(np.broadcast_to(f0 * 0.01, (size, size, 3)).astype(_F32),
                     np.broadcast_to(f0, (size, size, 3)).astype(_F32), rough, height)
    else:
        col = pick_colour(rng, "paint", 0.12)
        raised = pick_colour(rng, "paint", 0.12) if rng.random() < 0.3 else col
        diffuse = _lerp(np.broadcast_to(col, (size, size, 3)), np.broadcast_to(raised, (size, size, 3)), motif)
        rough = rng.uniform(0.2, 0.6) + 0.04 * fbm(rng, size, 24, 3)
        base = Layer(diffuse, _grey(_f0(rng, 0.04, 0.05), size), rough, height)
    grime_col = pick_colour(rng, "leather", 0.2) * 0.4
    if perforated:  # the background seen through the holes: dark, matte, far below
        grime_col = pick_colour(rng, "asphalt", 0.3) * rng.uniform(0.3, 1.0)
        residue = smoothstep(0.3, 0.7, recess)
        height = height - 2 * depth * residue
    grime = Layer(np.broadcast_to(grime_col, (size, size, 3)).astype(_F32), _grey(0.035, size),
                  np.full((size, size), 0.85, _F32), height)
    return mix_layers(base, grime, residue)


def printed(rng: np.random.Generator, size: int) -> Layer:
    """Printed paper, card or wrapping: stripes, dots, plaid or blobs in 2-4 inks on a fibrous
    sheet, sometimes with raised metallic foil."""
    u, v = grid_uv(size)
    paper = pick_colour(rng, "paint", 0.1) if rng.random() < 0.5 else pick_colour(rng, "concrete", 0.05) * 1.1
    fibres = fbm(rng, size, 48, 3)
    diffuse = _colour_field(paper, fibres, 0.03)
    rough = rng.uniform(0.3, 0.9) + 0.03 * fibres
    spec = _grey(_f0(rng, 0.035, 0.05), size)
    height = 0.0004 * fibres
    foil_layer = rng.integers(-1, 3) if rng.random() < 0.35 else -1
    for ink in range(int(rng.integers(1, 4))):
        kind = rng.choice(["stripes", "dots", "plaid", "blobs"])
        k = int(rng.integers(2, 16))
        if kind == "stripes":
            t = (u * k + (v * k if rng.random() < 0.4 else 0)) % 1.0
            mask = smoothstep(0.0, 0.02, t) * (1 - smoothstep(rng.uniform(0.1, 0.5), rng.uniform(0.5, 0.52), t))
        elif kind == "dots":
            fu, fv = (u * k) % 1.0 - 0.5, (v * k + 0.5 * (np.floor(u * k) % 2)) % 1.0 - 0.5
            mask = 1 - smoothstep(0.2, 0.22, np.sqrt(fu**2 + fv**2) / rng.uniform(0.5, 1.5))
        elif kind == "plaid":
            w = rng.uniform(0.1, 0.4)
            mask = np.maximum(((u * k) % 1.0 < w).astype(_F32), ((v * k) % 1.0 < w).astype(_F32)) * 0.7
        else:
            mask = smoothstep(0.3, 0.4, fbm(rng, size, rng.uniform(4, 12), 3))
        mask = np.broadcast_to(np.asarray(mask, _F32), (size, size))
        if ink == foil_layer:
            _, f0 = pick_metal(rng, ("gold", "silver", "copper", "aluminium"))
            diffuse = _lerp(diffuse, np.broadcast_to(f0 * 0.01, (size, size, 3)), mask)
            spec = _lerp(spec, np.broadcast_to(f0, (size, size, 3)), mask)
            rough = _lerp(rough, np.full((size, size), rng.uniform(0.15, 0.4), _F32), mask)
            height = height + 0.001 * mask
        else:
            ink_col = pick_colour(rng, "paint", 0.1)
            # Inks are translucent: they multiply the paper's colour.
            diffuse = _lerp(diffuse, diffuse * np.clip(ink_col / np.maximum(paper, 0.05), 0, 1.5), mask)
    return Layer(diffuse.astype(_F32), spec, np.asarray(rough, _F32), height.astype(_F32))


def plastic(rng: np.random.Generator, size: int) -> Layer:
    """Moulded plastic: a uniform (often saturated) colour, stippled, grained or smooth with
    ribs; bump tops glossier than the hollows."""
    col = pick_colour(rng, "paint", 0.12)
    kind = rng.choice(["stipple", "grain", "smooth"])
    if kind == "stipple":
        tex = normalize01(fbm(rng, size, rng.uniform(24, 96), 2, 0.4))
        depth = rng.uniform(0.0005, 0.002)
    elif kind == "grain":
        cells = int(rng.integers(30, 80))
        tex = smoothstep(0.0, 0.15, voronoi(rng, size, cells, 1.0).edge)
        depth = rng.uniform(0.0005, 0.0015)
    else:
        tex = 0.5 + 0.1 * fbm(rng, size, 8, 3)
        depth = rng.uniform(0.0002, 0.0008)
    height = depth * tex
    if rng.random() < 0.3:
        ribs = _motif(rng, size)
        height = height + rng.uniform(0.002, 0.008) * ribs
    diffuse = _colour_field(col, fbm(rng, size, 4, 3), 0.04)
    rough = rng.uniform(0.2, 0.65) - rng.uniform(0.0, 0.2) * (tex - 0.5)
    scratch = _scratches(rng, size, rng.uniform(0.0, 0.03), 2, 0.8) if rng.random() < 0.4 else 0.0
    rough = rough + 0.15 * scratch
    height = height - 0.0005 * scratch
    spec = _grey(_f0(rng, 0.04, 0.05), size)
    return Layer(diffuse, spec, np.asarray(rough, _F32), np.asarray(height, _F32))


def marble(rng: np.random.Generator, size: int) -> Layer:
    """Polished or honed marble, slab or tiles: turbulent veins at two scales over a cloudy base."""
    u, v = grid_uv(size)
    base = pick_colour(rng, "marble", 0.08)
    dark_marble = float(base.mean()) < 0.1
    vein_col = base * rng.uniform(0.3, 0.7) if not dark_marble else np.clip(base * 6 + 0.3, 0, 0.8)
    cloud = fbm(rng, size, rng.uniform(2, 5), 5, 0.55)
    phase = np.zeros((size, size), _F32)
    joint = np.zeros((size, size), _F32)
    if rng.random() < 0.4:  # cut into tiles: veins jump at the joints
        n = int(rng.choice([1, 2, 3, 4]))
        ids, edge, _, _ = _brick_grid(rng, size, n, n, np.zeros(n), 0.0)
        phase = _per_cell(rng, ids, n * n) * 10
        joint = 1 - smoothstep(0.0, 1.0 * size / 256 + 0.5, edge)
    veins = np.zeros((size, size), _F32)
    for k, width, strength in ((int(rng.integers(1, 3)), rng.uniform(0.03, 0.1), 1.0),
                               (int(rng.integers(2, 6)), rng.uniform(0.01, 0.04), rng.uniform(0.3, 0.8))):
        # Veins are level lines of a gently turbulent coordinate: low-frequency, few octaves,
        # so they meander instead of scribbling.
        turb = fbm(rng, size, rng.uniform(1.5, 3), 5, 0.5)
        a, b = (int(x) for x in rng.integers(0, 2, size=2))
        coord = k * (u * (1 + a) + v * b) + rng.uniform(0.3, 0.9) * turb + phase
        dist = np.abs(np.sin(np.pi * coord))
        halo = rng.uniform(0.2, 0.5) * (1 - smoothstep(0.0, width * rng.uniform(3, 8), dist))
        veins = np.maximum(veins, strength * np.maximum(1 - smoothstep(0.0, width, dist), halo))
    diffuse = _lerp(_colour_field(base, cloud, 0.06), np.broadcast_to(vein_col, (size, size, 3)), veins)
    diffuse = diffuse * (1 - 0.7 * joint)[..., None]
    polished = rng.random() < 0.7
    rough = (rng.uniform(0.05, 0.2) if polished else rng.uniform(0.3, 0.5)) + 0.05 * veins + 0.6 * joint
    height = rng.uniform(0.0002, 0.0008) * (0.3 * fbm(rng, size, 32, 2) - veins * 0.5) - 0.002 * joint
    spec = _grey(_f0(rng, 0.04, 0.055), size)
    return Layer(diffuse.astype(_F32), spec, np.asarray(rough, _F32), height.astype(_F32))


def rock(rng: np.random.Generator, size: int) -> Layer:
    """Natural rock (ridged multifractal relief, strata, lichen) or tree bark (vertical furrows)."""
    bark = rng.random() < 0.3
    if bark:
        furrows = normalize01(1 - np.abs(fbm(rng, size, (rng.uniform(1, 3), rng.uniform(8, 20)), 4)))
        plates = fbm(rng, size, (6, 12), 3)
        relief = furrows**2 + 0.15 * plates
        depth = rng.uniform(0.01, 0.03)
        base = pick_colour(rng, "bark", 0.15)
        diffuse = _colour_field(base, 0.3 * (relief - 0.5) + 0.1 * plates, 1.0)
        rough = rng.uniform(0.75, 0.95) + 0.03 * plates
    else:
        relief = 0.6 * ridged(rng, size, rng.uniform(2, 5), 5) + 0.4 * normalize01(fbm(rng, size, 8, 5))
        depth = rng.uniform(0.01, 0.04)
        base = pick_colour(rng, "stone", 0.15)
        strata = np.sin(2 * np.pi * (int(rng.integers(2, 10)) * grid_uv(size)[1] + 0.3 * fbm(rng, size, 3, 3)))
        tone = 0.1 * fbm(rng, size, 6, 4) + rng.uniform(0.0, 0.12) * strata
        diffuse = _colour_field(base, tone + 0.15 * (relief - 0.5), 1.0)
        rough = rng.uniform(0.55, 0.9) - 0.1 * relief + 0.03 * fbm(rng, size, 32, 2)
    if rng.random() < 0.45:  # lichen or moss patches, flat and rough
        cells = int(rng.integers(6, 20))
        vor = voronoi(rng, size, cells, 1.0)
        patch = (1 - smoothstep(0.2, 0.45, vor.f1 + 0.15 * fbm(rng, size, 24, 2)))
        patch = patch * (_per_cell(rng, vor.cell, cells * cells) < rng.uniform(0.2, 0.6))
        lichen = _colour_field(pick_colour(rng, "lichen", 0.15), fbm(rng, size, 32, 2), 0.2)
        diffuse = _lerp(diffuse, lichen, patch)
        rough = rough + patch * (0.95 - rough)
        relief = relief + 0.05 * patch
    spec = _grey(_f0(rng, 0.03, 0.045), size)
    return Layer(diffuse.astype(_F32), spec, np.asarray(rough, _F32), (depth * relief).astype(_F32))


def ground(rng: np.random.Generator, size: int) -> Layer:
    """Loose ground: gravel of rounded pebbles in dark voids, or sand with wind ripples."""
    if rng.random() < 0.55:
        cells = int(rng.integers(8, 36))
        du, dv = _warp_field(rng, size, 0.3 / cells, 6)
        vor = voronoi(rng, size, cells, 1.0, du, dv)
        n = cells * cells
        radius = rng.uniform(0.45, 0.7) * (0.8 + 0.4 * _per_cell(rng, vor.cell, n))
        pebble = np.sqrt(np.clip(1 - (vor.f1 / radius) ** 2, 0, 1)) * smoothstep(0.0, 0.08, vor.edge)
        col = _palette_mix(rng, rng.choice(["stone", "aggregate", "sand"]), vor.cell, n, 0.2)
        diffuse = col * (0.35 + 0.65 * smoothstep(0.0, 0.3, pebble))[..., None] * np.exp(
            0.08 * fbm(rng, size, 64, 2))[..., None]
        height = rng.uniform(0.01, 0.03) * (pebble + 0.03 * fbm(rng, size, 64, 2))
        rough = rng.uniform(0.45, 0.8) - 0.1 * pebble + 0.3 * (1 - smoothstep(0.0, 0.2, pebble))
    else:
        u, v = grid_uv(size)
        k = int(rng.integers(3, 12))
        a, b = (int(x) for x in rng.integers(0, 2, size=2))
        ripple = np.sin(2 * np.pi * (k * (u * (1 + a) + v * b) + 0.4 * fbm(rng, size, 2, 3)))
        ripple = 0.5 + 0.5 * np.sign(ripple) * np.abs(ripple) ** 0.7
        grains = fbm(rng, size, 128, 2)
        height = rng.uniform(0.002, 0.008) * (ripple + 0.05 * grains)
        base = pick_colour(rng, "sand", 0.1)
        diffuse = _colour_field(base, 0.15 * grains + 0.05 * fbm(rng, size, 4, 3) + 0.05 * ripple, 1.0)
        rough = rng.uniform(0.8, 1.0) + 0.02 * grains
    spec = _grey(_f0(rng, 0.025, 0.04), size)
    return Layer(diffuse.astype(_F32), spec, np.asarray(rough, _F32), height.astype(_F32))


def mix_layers(a: Layer, b: Layer, mask: np.ndarray) -> Layer:
    """Blend two layers: ``b`` where ``mask`` (``(H, W)`` in [0, 1]) is 1, ``a`` where 0."""
    return Layer(
        _lerp(a.diffuse, b.diffuse, mask),
        _lerp(a.specular, b.specular, mask),
        _lerp(a.roughness, b.roughness, mask),
        _lerp(a.height, b.height, mask),
    )


#: Family name -> generator function, in a fixed order (seeded choices index into it).
FAMILY_FUNCTIONS: dict[str, FamilyFn] = {
    "bricks": bricks,
    "tiles": tiles,
    "planks": planks,
    "stones": stones,
    "plaster": plaster,
    "brushed_metal": brushed_metal,
    "hammered_metal": hammered_metal,
    "fabric": fabric,
    "leather": leather,
    "cracked_ground": cracked_ground,
    "asphalt": asphalt,
    "terrazzo": terrazzo,
    "painted": painted,
    "embossed": embossed,
    "printed": printed,
    "plastic": plastic,
    "marble": marble,
    "rock": rock,
    "ground": ground,
}

#: Families that are metal everywhere ("always") or in some draws or regions ("sometimes");
#: every other family is dielectric everywhere.
FAMILY_METAL: dict[str, str] = {
    "brushed_metal": "always",
    "hammered_metal": "always",
    "painted": "sometimes",
    "embossed": "sometimes",
    "printed": "sometimes",
}

#: Family name -> one-line description (first paragraph of the function's docstring).
FAMILY_DESCRIPTIONS: dict[str, str] = {
    name: " ".join(line.strip() for line in (fn.__doc__ or "").strip().split("\n\n")[0].splitlines())
    for name, fn in FAMILY_FUNCTIONS.items()
}
