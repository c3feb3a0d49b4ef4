"""Build the real-material training pool from Debian game-data packages (``make data``).

Reads the installed packages (or packages unpacked under ``--root``), converts every usable
material to the project's conventions (:mod:`surfacenet_cli.training.pool`), drops near
duplicates (among themselves and against ``../shared/data``'s materials), and writes

- ``data/pool/<family>/<id>/`` in the ``pbr`` layout (maps at most 512 px), ignored by git: one
  ``material_folder`` training source per family, so that each family gets its own weight;
- ``configs/pool-manifest.json``: per material the package and version, original files, licence
  (from the package's ``/usr/share/doc/PKG/copyright``), conversions, roughness source, checks
  and perceptual hashes; and every candidate that was left out, with the reason.

Families (docs/material-pool.md has the conventions and the checks behind them):

==============  =====================  =======================================================
family          package                maps used
==============  =====================  =======================================================
redeclipse      redeclipse-data        ``X`` / ``X_c`` / ``X_d`` colour, ``X_n`` normal,
                                       ``X_z`` height (green-sign checks only); ``X_s`` (specular
                                       intensity) unused; roughness constant from the world
                                       shaders' Blinn-Phong exponent 32
0ad_terrain     0ad-data               terrains (``art/terrains/**.xml``): baseTex, normTex;
                                       specTex unused; roughness constant from the terrain
                                       material's specular power (effectSettings[1], 15)
0ad_model       0ad-data               the actors' textures (``art/actors/**.xml``) likewise,
                                       specular power of the actor's material (mostly 50)
supertuxkart    supertuxkart-data      ``materials.xml`` entries with a normal-map and a
                                       gloss-map: gloss R -> roughness through STK's exponent
                                       2^(10 g + 1), G -> metallic
==============  =====================  =======================================================

Usage::

    python scripts/build_pool.py                      # / as root, writes data/pool
    python scripts/build_pool.py --root /tmp/debroot  # packages unpacked with dpkg -x
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
import shutil
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from surfacenet_cli import io as sio  # noqa: E402
from surfacenet_cli.errors import SurfaceNetError  # noqa: E402
from surfacenet_cli.training import pool  # noqa: E402
from surfacenet_cli.training.materials import green_contradicts_height, load_material  # noqa: E402

#: Constant roughness of the families whose renderer has one specular exponent per material.
REDECLIPSE_EXPONENT = 32.0  # config/glsl.cfg (redeclipse-common 1.6.0): world shaders' pow(., 32)
ZEROAD_EXPONENT = 15.0  # art/materials/terrain_*.xml: effectSettings = "strength 15.0 0.0"
ZEROAD_MODEL_EXPONENT = 50.0  # art/materials/*.xml of the model shaders without effectSettings
#: A colour map with more than this share of pixels under half opacity is a cut-out (leaves,
#: fences, decals), not a surface.
CUTOUT_SHARE = 0.05

#: Red Eclipse folders that hold models' UV atlases, HUD pictures and particles, not surfaces.
REDECLIPSE_SKIP = ("actors", "weapons", "vanities", "props", "projectiles", "vegetation", "textures",
                   "particles", "crosshairs", "skyboxes", "nieb", "caustics", "blendbrush", "fonts", "maps")

#: A material whose integrability ratio (after the family's convention) is below this has the
#: other green sign and is flipped; between it and its inverse the family's convention stands.
FLIP_BELOW = 0.8
#: A family is "mixed" when more than this share of its materials whose stored maps the
#: integrability test decides has the minority's convention; in a mixed family the materials
#: the test leaves undecided (and no height map settles) are left out: their green sign is a guess.
MIXED_SHARE = 0.1


@dataclass
class Candidate:
    """A material found in a package, before conversion."""

    id: str
    family: str
    package: str
    files: dict[str, str]  # role -> path as the package installs it (or zip member)
    licence: str
    read: Callable[[str], np.ndarray]  # role -> stored pixels (H, W, C) in [0, 1]
    roughness: str  # "constant:<exponent>" or "stk-gloss"
    notes: list[str] = field(default_factory=list)
    alpha_is_opacity: bool = True  # False where the colour map's alpha is a mask (0 A.D.'s player colour)


# ------------------------------------------------------------------------------- packages


def copyright_licences(path: Path) -> list[tuple[list[str], str]]:
    """The licence paragraphs of an installed package's copyright file."""
    return pool.copyright_licences(path.read_text(errors="replace"))


licence_of = pool.licence_of


def package_version(root: Path, package: str) -> str:
    changelog = root / "usr/share/doc" / package / "changelog.Debian.gz"
    if not changelog.is_file():
        return "unknown"
    with gzip.open(changelog, "rt", errors="replace") as f:
        match = re.match(r"\S+ \(([^)]+)\)", f.readline())
    return match.group(1) if match else "unknown"


def read_stored(path: Path) -> np.ndarray:
    """A file's stored values, ``(H, W, C)`` float32 in [0, 1], every channel (alpha kept)."""
    pixels = np.asarray(sio.read_pixels(path), dtype=np.float32)
    return pixels[..., None] if pixels.ndim == 2 else pixels


def _file_reader(base: Path) -> Callable[[str], np.ndarray]:
    def read(relative: str) -> np.ndarray:
        return read_stored(base / relative)
    return read


# ------------------------------------------------------------------------------- families


def _first(folder: Path, stems: list[str]) -> Path | None:
    for stem in stems:
        for ext in (".png", ".jpg", ".jpeg", ".tga"):
            if (folder / (stem + ext)).is_file():
                return folder / (stem + ext)
    return None


def redeclipse(root: Path) -> Iterator[Candidate]:
    """Red Eclipse's world textures: every ``X_n`` with a colour map beside it."""
    data = root / "usr/share/games/redeclipse/data"
    paragraphs = copyright_licences(root / "usr/share/doc/redeclipse-data/copyright")
    read = _file_reader(data)
    for normal in sorted(data.rglob("*_n.*")):
        relative = normal.relative_to(data)
        if relative.parts[0] in REDECLIPSE_SKIP or normal.suffix.lower() not in (".png", ".jpg"):
            continue
        stem = normal.stem[:-2]
        # Colour maps: X, X_c, X_d, X_diffuse; else the first of the recoloured variants Xa, X_a.
        colour = _first(normal.parent, [stem, stem + "_c", stem + "_d", stem + "_diffuse", stem + "a", stem + "_a"])
        files = {"normal": str(relative)}
        if colour is None:
            yield Candidate(_id("redeclipse", relative, stem), "redeclipse", "redeclipse-data", files, "", read,
                            "", ["no colour map"])
            continue
        files["basecolor"] = str(colour.relative_to(data))
        for role, suffix in (("height", "_z"), ("specular", "_s")):
            extra = _first(normal.parent, [stem + suffix])
            if extra is not None:
                files[role] = str(extra.relative_to(data))
        licence = licence_of(paragraphs, "data/" + str(relative))
        yield Candidate(_id("redeclipse", relative, stem), "redeclipse", "redeclipse-data", files, licence, read,
                        f"constant:{REDECLIPSE_EXPONENT:g}")


def _id(family: str, relative: Path, stem: str) -> str:
    parts = [p for p in relative.parent.parts] + [stem]
    return family + "__" + re.sub(r"[^A-Za-z0-9]+", "_", "_".join(parts)).strip("_")


def _effect_exponent(z: zipfile.ZipFile, names: set[str], material: str, default: float) -> float:
    """The specular power (effectSettings' second value) of a 0 A.D. material file."""
    member = "art/materials/" + material
    if member not in names:
        return default
    match = re.search(r'name="effectSettings"\s+value="\s*\S+\s+([0-9.]+)', z.read(member).decode(errors="replace"))
    return float(match.group(1)) if match else default


def _zeroad_terrains(z: zipfile.ZipFile, names: set[str]) -> dict[str, list[tuple[str, str, str, float, str]]]:
    """normTex -> [(terrain XML, baseTex, specTex, exponent, material)] of art/terrains/."""
    by_normal: dict[str, list[tuple[str, str, str, float, str]]] = {}
    for member in sorted(n for n in names if n.startswith("art/terrains/") and n.endswith(".xml")):
        try:
            doc = ElementTree.fromstring(z.read(member))
        except ElementTree.ParseError:
            continue
        textures = {t.get("name"): t.get("file") for t in doc.iter("texture")}
        material = (doc.findtext("material") or "terrain_norm_spec.xml").strip()
        if textures.get("normTex") and textures.get("baseTex"):
            exponent = _effect_exponent(z, names, material, ZEROAD_EXPONENT)
            by_normal.setdefault(textures["normTex"], []).append(
                (member, textures["baseTex"], textures.get("specTex") or "", exponent, material))
    return by_normal


def _zeroad_skins(z: zipfile.ZipFile, names: set[str]) -> dict[str, list[tuple[str, str, str, float, str]]]:
    """normTex -> [(actor XML, baseTex, specTex, exponent, material)] of the actors' variants."""
    by_normal: dict[str, list[tuple[str, str, str, float, str]]] = {}
    for member in sorted(n for n in names if n.startswith("art/actors/") and n.endswith(".xml")):
        try:
            doc = ElementTree.fromstring(z.read(member))
        except ElementTree.ParseError:
            continue
        actor_material = (doc.findtext(".//material") or "").strip()
        for variant in doc.iter("variant"):
            textures = {t.get("name"): t.get("file") for t in variant.iter("texture")}
            if not (textures.get("normTex") and textures.get("baseTex")):
                continue
            material = (variant.findtext("material") or actor_material).strip()
            exponent = _effect_exponent(z, names, material, ZEROAD_MODEL_EXPONENT) if material else ZEROAD_MODEL_EXPONENT
            by_normal.setdefault(textures["normTex"], []).append(
                (member, textures["baseTex"], textures.get("specTex") or "", exponent, material))
    return by_normal


def zeroad(root: Path, scratch: Path, kind: str) -> Iterator[Candidate]:
    """0 A.D.'s terrains (``kind`` terrain) or model textures (``kind`` model) with a normal map:
    one material per distinct normal map, with the base texture named like it when one uses it
    (else the first in file order)."""
    archive = root / "usr/share/games/0ad/mods/public/public.zip"
    paragraphs = copyright_licences(root / "usr/share/doc/0ad-data/copyright")
    z = zipfile.ZipFile(archive)  # stays open: the candidates read from it after this returns
    names = set(z.namelist())

    def read(member: str) -> np.ndarray:
        target = scratch / member.replace("/", "__")
        if not target.exists():
            with z.open(member) as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst)
        return read_stored(target)

    if kind == "terrain":
        folder, uses = "art/textures/terrain/", _zeroad_terrains(z, names)
    else:
        folder, uses = "art/textures/skins/", _zeroad_skins(z, names)

    def member_of(file: str) -> str | None:
        for candidate in (folder + file, folder + file + ".cached.dds"):
            if candidate in names:
                return candidate
        return None

    for normal_file, found in sorted(uses.items()):
        stem = normal_file.rsplit("/", 1)[-1].split(".")[0].removesuffix("_norm")
        found.sort(key=lambda t: (t[1].rsplit("/", 1)[-1].split(".")[0] != stem, t[0]))
        used_by, base, spec, exponent, material = found[0]
        normal_member, base_member = member_of(normal_file), member_of(base)
        files = {kind if kind == "terrain" else "actor": used_by, "normal": normal_member or normal_file,
                 "basecolor": base_member or base}
        if spec and member_of(spec):
            files["specular"] = member_of(spec)
        notes = [] if normal_member and base_member else ["texture missing from the archive"]
        if "norm" not in normal_file.rsplit("/", 1)[-1].lower():
            # One actor names its colour texture as normTex; such a "normal map" is not one.
            notes.append(f"normTex {normal_file} is not a normal map file")
            stem += "_as_normal"
        yield Candidate(_id("0ad", Path(kind) / normal_file, stem), f"0ad_{kind}", "0ad-data", files,
                        licence_of(paragraphs, "binaries/data/mods/public/" + files["normal"]), read,
                        f"constant:{exponent:g}", notes,
                        # Terrains ignore alpha; player_trans / no_trans models use it as a mask.
                        alpha_is_opacity=kind == "model" and "player" not in material and "no_trans" not in material)


def supertuxkart(root: Path) -> Iterator[Candidate]:
    """SuperTuxKart's materials with a normal map and a gloss map (textures/ and tracks/;
    karts and library models are UV atlases of single objects)."""
    base = root / "usr/share/games/supertuxkart"
    data = base / "data"
    paragraphs = copyright_licences(root / "usr/share/doc/supertuxkart-data/copyright")
    read = _file_reader(data)
    seen: set[str] = set()
    for listing in sorted(list((data / "textures").glob("materials.xml")) + list((data / "tracks").glob("*/materials.xml"))):
        try:
            doc = ElementTree.parse(listing).getroot()
        except ElementTree.ParseError:
            continue
        for entry in doc.iter("material"):
            colour, normal, gloss = entry.get("name"), entry.get("normal-map"), entry.get("gloss-map")
            if not (colour and normal and gloss):
                continue
            paths = {}
            for role, name in (("basecolor", colour), ("normal", normal), ("gloss", gloss)):
                # Textures are looked up beside the listing first, then in data/textures.
                for folder in (listing.parent, data / "textures"):
                    if (folder / name).is_file():
                        paths[role] = str((folder / name).relative_to(data))
                        break
            stem = Path(colour).stem
            material_id = _id("supertuxkart", Path(paths.get("basecolor", colour)), stem)
            if material_id in seen:
                continue
            seen.add(material_id)
            missing = [r for r in ("basecolor", "normal", "gloss") if r not in paths]
            licences = {licence_of(paragraphs, "data/" + p) for p in paths.values()}
            licence = licences.pop() if len(licences) == 1 else " and ".join(sorted(licences))
            yield Candidate(material_id, "supertuxkart", "supertuxkart-data", paths, licence, read, "stk-gloss",
                            [f"{', '.join(missing)} not found"] if missing else [])


# ----------------------------------------------------------------------------- conversion


def _fit(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Box-downscale ``values`` to ``shape`` when it is an integer multiple of it."""
    h, w = values.shape[:2]
    if (h, w) == shape:
        return values
    fy, fx = h // shape[0], w // shape[1]
    if fy < 1 or fx < 1 or h != fy * shape[0] or w != fx * shape[1]:
        raise ValueError(f"{w}x{h} does not scale to {shape[1]}x{shape[0]}")
    c = values.shape[2]
    return values.reshape(shape[0], fy, shape[1], fx, c).mean(axis=(1, 3)).astype(np.float32)


def convert(candidate: Candidate, family_flip: bool) -> tuple[pool.PoolMaterial, dict]:
    """Read and convert one candidate; returns the material and its checks."""
    conversions: list[str] = []
    colour = candidate.read(candidate.files["basecolor"])
    if candidate.alpha_is_opacity and colour.shape[-1] in (2, 4) and float(np.mean(colour[..., -1] < 0.5)) > CUTOUT_SHARE:
        raise ValueError(f"cut-out texture: {np.mean(colour[..., -1] < 0.5):.0%} of the colour map under half opacity")
    colour = colour[..., : 1 if colour.shape[-1] < 3 else 3]
    if colour.shape[-1] == 1:
        colour = np.repeat(colour, 3, axis=-1)
    colour = pool.downscale(colour)
    shape = colour.shape[:2]
    normal_stored = pool.downscale(candidate.read(candidate.files["normal"])[..., :3])
    if normal_stored.shape[-1] < 3:
        raise ValueError("the normal map has fewer than 3 channels")
    if normal_stored.shape[:2] != shape:
        small = tuple(min(a, b) for a, b in zip(shape, normal_stored.shape[:2], strict=True))
        colour, normal_stored = _fit(colour, small), _fit(normal_stored, small)
        shape = small
        conversions.append(f"colour and normal maps brought to one size ({shape[1]}x{shape[0]})")
    raw = pool.decode_normal(normal_stored)
    raw_stats = pool.normal_statistics(raw)
    if family_flip:
        normal_stored = pool.flip_green(normal_stored)
        conversions.append("green flipped (DirectX -> OpenGL, the family's convention)")
    normal = pool.decode_normal(normal_stored)
    # Per material: a clear integrability verdict overrides the family's convention; where it is
    # undecided, a height map (if any) may; else the family's convention stands.
    ratio = pool.integrability_ratio(normal)
    height_says_flip = height = None
    if "height" in candidate.files:
        height = pool.downscale(candidate.read(candidate.files["height"])[..., :1])
        if height.shape[:2] == shape:
            height_says_flip = bool(green_contradicts_height(normal, height))
        else:
            height = None
    why = None
    decided_by = "integrability" if not FLIP_BELOW <= ratio <= 1.0 / FLIP_BELOW else "family convention"
    if ratio < FLIP_BELOW:
        why = f"integrability ratio {ratio:.2f}"
    elif decided_by == "family convention" and height_says_flip:
        why, decided_by = "the height map", "height map"
    if why:
        normal_stored = pool.flip_green(normal_stored)
        normal = pool.decode_normal(normal_stored)
        conversions.append(f"green flipped for this material ({why} contradicts the family's convention)")
    linear = pool.srgb_decode(colour)
    metallic = None
    if candidate.roughness.startswith("constant:"):
        exponent = float(candidate.roughness.split(":", 1)[1])
        roughness = np.full(shape + (1,), float(pool.exponent_to_roughness(exponent)), dtype=np.float32)
        roughness_source = f"constant: the renderer's Blinn-Phong exponent {exponent:g} -> r = (2/(n+2))^(1/4)"
        conversions.append(roughness_source)
    else:
        gloss = _fit(pool.downscale(candidate.read(candidate.files["gloss"])[..., :3]), shape)
        roughness = pool.stk_gloss_to_roughness(pool.unpack_channel(gloss, "r"))
        metallic = np.clip(pool.unpack_channel(gloss, "g"), 0.0, 1.0)
        roughness_source = "per-pixel: gloss map R, STK exponent n = 2^(10 g + 1) -> r = (2/(n+2))^(1/4)"
        conversions += [roughness_source, "metallic from the gloss map's G (packed channels)"]
    if "specular" in candidate.files:
        conversions.append("specular-intensity map not used (dielectric F0 = 0.04)")
    conversions.append(f"maps box-downscaled to at most {pool.MAX_SIDE} px ({shape[1]}x{shape[0]})")
    stats = pool.normal_statistics(normal)
    checks = {
        "mean_z": round(stats["mean_z"], 4),
        "mean_z_as_stored": round(raw_stats["mean_z"], 4),
        "integrability_ratio_as_stored": pool.finite_or_none(pool.integrability_ratio(raw)),
        "integrability_ratio": pool.finite_or_none(pool.integrability_ratio(normal)),
        "height_contradicts_green": height_says_flip,
    }
    checks["green_sign_from"] = decided_by
    if height is not None:
        # The absolute test: both positive = the relief reads the right way up (white = high).
        checks["height_slope_correlations"] = [round(c, 3) for c in pool.slope_correlations(normal, height)]
    material = pool.PoolMaterial(candidate.id, linear, normal, roughness, metallic)
    return material, {"conversions": conversions, "roughness_source": roughness_source, "checks": checks}


# ------------------------------------------------------------------------------- reference


def reference_hashes(shared: Path) -> list[tuple[str, tuple[int, int]]]:
    """Hashes of ../shared/data's labelled materials (pbr/ folders and des19/gt strips)."""
    out = []
    for folder in sorted((shared / "pbr").glob("*/")) if (shared / "pbr").is_dir() else []:
        try:
            m = load_material(folder)
        except SurfaceNetError:
            continue
        out.append((f"pbr/{folder.name}", pool.material_hashes(m.maps["diffuse"], m.maps["normal"])))
    for strip in sorted((shared / "des19/gt").glob("*.png")) if (shared / "des19/gt").is_dir() else []:
        try:
            m = load_material(strip)
        except SurfaceNetError:
            continue
        out.append((f"des19/{strip.stem}", pool.material_hashes(m.maps["diffuse"], m.maps["normal"])))
    return out


# ------------------------------------------------------------------------------------ main


FAMILIES = ("redeclipse", "0ad_terrain", "0ad_model", "supertuxkart")
PACKAGES = {"redeclipse": "redeclipse-data", "0ad_terrain": "0ad-data", "0ad_model": "0ad-data",
            "supertuxkart": "supertuxkart-data"}


def family_convention(family: str, candidates: list[Candidate], sample: int = 24) -> tuple[bool, list[float]]:
    """Whether the family's maps are DirectX (median integrability ratio < 1 as OpenGL) on a
    spread-out sample of its materials; returns (flip, the sample's ratios)."""
    usable = [c for c in candidates if not c.notes and pool.licence_allowed(c.licence)]
    picks = usable[:: max(1, len(usable) // sample)][:sample]
    ratios = []
    for c in picks:
        try:
            n = pool.decode_normal(pool.downscale(c.read(c.files["normal"])[..., :3]))
        except (SurfaceNetError, ValueError, OSError):
            continue
        ratios.append(round(pool.integrability_ratio(n), 3))
    return (bool(ratios) and float(np.median(ratios)) < 1.0), ratios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("/"), help="where the packages are installed (default /)")
    parser.add_argument("--out", type=Path, default=REPO / "data/pool")
    parser.add_argument("--manifest", type=Path, default=REPO / "configs/pool-manifest.json")
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared/data",
                        help="../shared/data: its materials are deduplicated against (skipped when absent)")
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--limit", type=int, default=0, help="at most this many candidates per family (0: all)")
    args = parser.parse_args(argv)
    start = time.monotonic()
    families = [f for f in args.families.split(",") if f]
    unknown = set(families) - set(FAMILIES)
    if unknown:
        parser.error(f"unknown families {', '.join(sorted(unknown))}; valid: {', '.join(FAMILIES)}")

    reference = reference_hashes(args.shared) if args.shared.is_dir() else []
    print(f"{len(reference)} reference materials from {args.shared}", file=sys.stderr)
    split = json.loads((REPO / "configs/split.json").read_text())
    validation = {n for names in split.get("validation", {}).values() for n in names}

    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    entries, left_out, family_report = [], [], {}
    kept_hashes: list[tuple[int, int]] = []
    seen_ids: set[str] = set()
    with tempfile.TemporaryDirectory() as scratch:
        for family in families:
            package = PACKAGES[family]
            if not (args.root / "usr/share/doc" / package / "copyright").is_file():
                print(f"{family}: {package} is not installed under {args.root}; skipped", file=sys.stderr)
                family_report[family] = {"package": package, "installed": False}
                continue
            version = package_version(args.root, package)
            finder = {"redeclipse": lambda: redeclipse(args.root),
                      "0ad_terrain": lambda: zeroad(args.root, Path(scratch), "terrain"),
                      "0ad_model": lambda: zeroad(args.root, Path(scratch), "model"),
                      "supertuxkart": lambda: supertuxkart(args.root)}[family]
            candidates = list(finder())
            if args.limit:
                candidates = candidates[: args.limit]
            flip, ratios = family_convention(family, candidates)
            family_report[family] = {"package": package, "version": version, "candidates": len(candidates),
                                     "convention": "DirectX (green flipped)" if flip else "OpenGL",
                                     "sample_integrability_ratios": ratios}
            print(f"{family}: {len(candidates)} candidates, {family_report[family]['convention']}", file=sys.stderr)
            for c in candidates:
                if c.id in seen_ids:
                    raise SystemExit(f"build_pool: two candidates named {c.id} ({c.files['normal']}); fix _id")
                seen_ids.add(c.id)
                if c.notes:
                    left_out.append({"id": c.id, "source": package, "reason": "; ".join(c.notes)})
                    continue
                if not pool.licence_allowed(c.licence):
                    left_out.append({"id": c.id, "source": package, "reason": f"licence {c.licence or 'unknown'!r} not allowed"})
                    continue
                if c.id in validation:
                    left_out.append({"id": c.id, "source": package, "reason": "name in the validation split"})
                    continue
                try:
                    material, info = convert(c, flip)
                except (SurfaceNetError, ValueError, OSError) as exc:
                    left_out.append({"id": c.id, "source": package, "reason": f"unreadable: {exc}"})
                    continue
                hashes = pool.material_hashes(material.basecolor, material.normal)
                dup = pool.find_duplicates([hashes], reference=[h for _, h in reference] + kept_hashes)
                if dup:
                    index = int(dup[0].split()[1])
                    match = reference[index][0] if index < len(reference) else entries[index - len(reference)]["id"]
                    left_out.append({"id": c.id, "source": package, "reason": f"near duplicate of {match}"})
                    continue
                record = {
                    "id": c.id,
                    "family": family,
                    "folder": f"{family}/{c.id}",
                    "source": {"debian_package": package, "version": version},
                    "original_files": c.files,
                    "licence": c.licence,
                    "licence_from": f"/usr/share/doc/{package}/copyright",
                    **info,
                    "metallic": material.metallic is not None,
                    "phash": {"basecolor": f"{hashes[0]:016x}", "normal": f"{hashes[1]:016x}"},
                }
                pool.write_pbr_folder(pool.PoolMaterial(material.id, material.basecolor, material.normal,
                                                        material.roughness, material.metallic, record),
                                      args.out / family)
                entries.append(record)
                kept_hashes.append(hashes)
            mine = [i for i, e in enumerate(entries) if e["family"] == family]
            ratios = [entries[i]["checks"]["integrability_ratio_as_stored"] for i in mine]
            ratios = [float("inf") if r is None else r for r in ratios]
            gl = sum(r > 1.0 / FLIP_BELOW for r in ratios)
            dx = sum(r < FLIP_BELOW for r in ratios)
            mixed = gl + dx > 0 and min(gl, dx) / (gl + dx) > MIXED_SHARE
            family_report[family].update({"stored_opengl": gl, "stored_directx": dx,
                                          "stored_undecided": len(ratios) - gl - dx, "mixed": mixed})
            if mixed:
                for i in reversed(mine):
                    if entries[i]["checks"]["green_sign_from"] == "family convention":
                        e = entries.pop(i)
                        kept_hashes.pop(i)
                        shutil.rmtree(args.out / family / e["id"])
                        left_out.append({"id": e["id"], "source": package,
                                         "reason": "green sign undecided (integrability ratio "
                                                   f"{e['checks']['integrability_ratio_as_stored']}) in a family of mixed conventions"})
            print(f"{family}: {sum(e['family'] == family for e in entries)} kept"
                  f"{' (mixed conventions)' if mixed else ''}", file=sys.stderr)

    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    manifest = {
        "_comment": "Written by scripts/build_pool.py (make data). Names and provenance only; the maps are "
                    "rebuilt into data/pool/ from the Debian packages.",
        "policy": {
            "licences": list(pool.ALLOWED_LICENCES),
            "normal_required": True,
            "roughness": "counted when the source gives roughness: a gloss map (per-pixel) or the renderer's "
                         "specular exponent for the material (constant); without either a material is left out",
            "duplicates": f"dropped when both perceptual hashes (base colour luminance, normal slope) are within "
                          f"{pool.DUPLICATE_DISTANCE} of 63 bits of a ../shared/data material or of an earlier one",
            "green_sign": f"per family the median integrability ratio picks OpenGL or DirectX; a material whose "
                          f"ratio is below {FLIP_BELOW} after that is flipped, one within [{FLIP_BELOW}, "
                          f"{1 / FLIP_BELOW:g}] keeps the family's sign (a contradicting height map flips it), "
                          f"except in a family of mixed conventions (minority over {MIXED_SHARE:.0%}), where "
                          "it is left out",
            "cut_outs": f"colour maps with over {CUTOUT_SHARE:.0%} of pixels under half opacity are left out",
            "max_side": pool.MAX_SIDE,
        },
        "families": family_report,
        "count": len(entries),
        "size_bytes": size,
        "build_seconds": round(time.monotonic() - start, 1),
        "materials": entries,
        "left_out": left_out,
    }
    args.manifest.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"{len(entries)} materials ({size / 2**20:.0f} MiB) in {args.out}; {len(left_out)} left out; "
          f"manifest {args.manifest}; {manifest['build_seconds']:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
