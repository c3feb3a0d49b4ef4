"""The des19 domain options of a ``deschaintre`` source: ``authors_share`` (photos rendered from
the maps with the authors' roughness lift) and ``stored_photo_share`` (the authors' own renders
of training strips as input photos).

Every test writes its own tiny data (gt strips with 64² tiles, authors' renders at 32², the real
set's 2:1 ratio); nothing here reads ../shared.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from surfacenet_cli.training import config as tc

GT_TILE, INPUT_TILE, CROP = 64, 32, 16
TRAIN, VALIDATION = ("a0", "a1", "a2"), ("v0",)
WITH_INPUT = ("a0", "a1", "v0")  # a2 has no authors' render


def _write_png(path: Path, values: np.ndarray) -> np.ndarray:
    codes = np.round(np.clip(values, 0, 1) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], "uint8")
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec) and out.write_image(codes)
    out.close()
    return codes.astype(np.float64) / 255


def make_des19(root: Path) -> dict[str, np.ndarray]:
    """des19/gt strips, des19/input strips (5 tiles, first = the render) and a split file under
    ``root``; returns each name's stored render tile ``(32, 32, 3)`` as read back."""
    rng = np.random.default_rng(3)
    (root / "des19" / "gt").mkdir(parents=True)
    (root / "des19" / "input").mkdir(parents=True)
    renders = {}
    for name in TRAIN + VALIDATION:
        strip = rng.uniform(0.05, 0.95, (GT_TILE, 4 * GT_TILE, 3))
        n = np.concatenate([rng.uniform(-0.4, 0.4, (GT_TILE, GT_TILE, 2)), np.ones((GT_TILE, GT_TILE, 1))], -1)
        strip[:, :GT_TILE] = (n / np.linalg.norm(n, axis=-1, keepdims=True) + 1) / 2
        _write_png(root / "des19" / "gt" / f"{name}.png", strip)
        if name in WITH_INPUT:
            stored = _write_png(root / "des19" / "input" / f"{name}.png",
                                rng.uniform(0, 1, (INPUT_TILE, 5 * INPUT_TILE, 3)))
            renders[name] = stored[:, :INPUT_TILE]
    split = {"validation": {"des19": list(VALIDATION)}, "train": {"des19": list(TRAIN)}, "real_holdout": []}
    (root / "split.json").write_text(json.dumps(split))
    return renders


def config(root: Path, **des19) -> dict:
    """tiny-test with a procedural pool and the des19 strips (weight 3), ``des19`` options added."""
    source = {"type": "deschaintre", "path": "des19/gt", "weight": 3.0, "split": "des19", **des19}
    data = {"root": str(root), "split_file": str(root / "split.json"), "real_photos": [],
            "sources": [{"type": "procedural", "weight": 1.0, "pool_size": 2, "resolution": 32, "refresh_every": 2},
                        source]}
    return tc.merge(tc.preset("tiny-test"), {"crop_size": CROP, "data": data})


def stream(root: Path, **des19):
    from surfacenet_cli.training.stream import DataStream

    return DataStream(config(root, **des19), rank=0, device=torch.device("cpu"))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("des19")
    return root, make_des19(root)


pytestmark = pytest.mark.usefixtures("one_thread")


def stats(t: torch.Tensor) -> list[tuple[float, float]]:
    """Per item: the float64 sum, and the sum weighted by a ramp over the pixels (which also
    catches moved pixels). Unlike a hash of the bytes they survive the last-bit differences
    between CPUs' vector code (AVX-512 and AVX2 builds of the same kernels)."""
    t = t.double()
    ramp = torch.linspace(0, 1, t.shape[-2] * t.shape[-1], dtype=torch.float64).view(t.shape[-2], t.shape[-1])
    return list(zip(t.sum(dim=(1, 2, 3)).tolist(), (t * ramp).sum(dim=(1, 2, 3)).tolist(), strict=True))


# Batches of `config(root)` (options absent) from the code before the options existed (0f68c9f^,
# run with this file's `make_des19` data): step -> (names, svbrdf stats, image stats).
BEFORE = {
    0: (["a0", "a2", "a2", "procedural_1844919046", "procedural_973955810", "procedural_973955810", "a0", "a1"],
        [(1137.43632, 565.01813), (1150.5793, 570.59431), (1140.16257, 573.16502), (516.47728, 258.6604),
         (391.86684, 194.52393), (394.91227, 194.6681), (1147.25436, 569.95045), (1137.20005, 562.91551)],
        [(467.60001, 237.81249), (443.26276, 210.67382), (264.71373, 154.4679), (319.83922, 178.72213),
         (180.52942, 82.78335), (165.60393, 93.90904), (349.02746, 162.22904), (394.63138, 205.6404)]),
    7: (["procedural_146568846", "a1", "a1", "a0", "a2", "a2", "a0", "a1"],
        [(640.94924, 323.97618), (1136.77496, 570.60194), (1141.28402, 571.21174), (1152.32946, 572.73876),
         (1149.88867, 577.42588), (1152.82941, 579.63018), (1144.57157, 572.22625), (1139.98415, 571.98098)],
        [(601.0706, 303.0458), (421.81962, 203.68148), (464.55295, 224.18246), (407.50981, 201.40962),
         (410.09413, 208.50773), (313.94118, 165.52219), (360.54119, 177.15724), (212.26275, 115.62216)]),
}


def test_options_off_give_the_batches_of_before(data):
    root, _ = data
    for options in ({}, {"authors_share": 0.0, "stored_photo_share": 0.0, "roughness_offset": None}):
        s = stream(root, **options)
        for step, (names, maps_stats, image_stats) in BEFORE.items():
            part = s.materials(step, 8, 0)
            assert set(part) == {"step", "svbrdf", "real", "names"}  # nothing new travels to the device
            batch = s.finish(part)
            assert batch.names == names
            # 5 decimals recorded; a changed draw moves these sums by far more.
            assert np.allclose(stats(batch.svbrdf), maps_stats, rtol=0, atol=2e-5)
            assert np.allclose(stats(batch.image), image_stats, rtol=0, atol=2e-5)


def test_shares_are_honoured_within_binomial_tolerance(data):
    root, _ = data
    s = stream(root, authors_share=0.5, stored_photo_share=0.3)
    counts = {"with_photo": 0, "stored": 0, "rendered": 0, "lifted": 0, "other": 0}
    for step in range(60):
        part = s.materials(step, 16, 0)
        for name, stored, offset in zip(part["names"], part["stored"].tolist(),
                                        part["roughness_offset"].tolist(), strict=True):
            base = name.split("+")[0]
            assert base not in VALIDATION
            assert stored == name.endswith("+stored") and (offset > 0) == name.endswith("+authors")
            if base.startswith("procedural"):
                assert not stored and offset == 0.0
                continue
            if base in WITH_INPUT:
                counts["with_photo"] += 1
                counts["stored"] += stored
            else:
                assert not stored  # a2 has no authors' render
            if not stored:
                counts["rendered"] += 1
                counts["lifted"] += offset > 0
                assert offset in (0.0, pytest.approx(0.05))  # FidelityConvention.roughness_offset
    for hits, n, p in ((counts["stored"], counts["with_photo"], 0.3), (counts["lifted"], counts["rendered"], 0.5)):
        assert n > 300
        assert abs(hits / n - p) < 4 * np.sqrt(p * (1 - p) / n), (hits, n, p)


def _find_window(photo: torch.Tensor, render: torch.Tensor):
    """The (top, left, Geometry) under which ``photo`` (3, c, c) is a crop of ``render`` (3, h, w)."""
    from surfacenet_cli.training.datasets import Geometry, apply_geometry

    c = photo.shape[-1]
    found = []
    for hflip in (False, True):
        for vflip in (False, True):
            for turns in range(4):
                geometry = Geometry(hflip, vflip, turns)
                for top in range(render.shape[1] - c + 1):
                    for left in range(render.shape[2] - c + 1):
                        window = render[:, top:top + c, left:left + c]
                        if torch.equal(apply_geometry(window, geometry, svbrdf=False), photo):
                            found.append((top, left, geometry))
    return found


def _check_pair(root: Path, render: np.ndarray, name: str, photo: torch.Tensor, maps: torch.Tensor) -> None:
    """``photo`` is pixel-equal to a crop of the stored 8-bit ``render`` (no resampling), under one
    window, and ``maps`` are the gt maps resampled to the render (as validation pairs them) under
    the same window, flips and turns."""
    from surfacenet_cli.training.datasets import apply_geometry
    from surfacenet_cli.training.evaluation import resize_maps
    from surfacenet_cli.training.materials import load_strip, stack_maps

    codes = photo.double() * 255
    assert float((codes - codes.round()).abs().max()) < 1e-3
    found = _find_window(codes.round(), torch.from_numpy(np.round(render * 255)).permute(2, 0, 1))
    # One window; its geometry up to equal transforms (both flips = a half turn).
    assert found and len({(top, left) for top, left, _ in found}) == 1
    top, left, geometry = found[0]
    gt = load_strip(root / "des19" / "gt" / f"{name}.png").maps
    paired = torch.from_numpy(stack_maps(resize_maps(gt, (INPUT_TILE, INPUT_TILE)))).permute(2, 0, 1)
    assert torch.equal(maps, apply_geometry(paired[:, top:top + CROP, left:left + CROP], geometry, svbrdf=True))


def test_stored_photos_are_the_authors_render_crops_with_the_maps_geometry(data):
    root, renders = data
    s = stream(root, stored_photo_share=1.0)
    seen = set()
    for step in range(3):
        part = s.materials(step, 8, 0)
        image = s.render(part)["image"]
        for j, name in enumerate(part["names"]):
            base = name.split("+")[0]
            if base not in WITH_INPUT:
                assert not bool(part["stored"][j])
                continue
            assert base not in VALIDATION and name.endswith("+stored") and bool(part["stored"][j])
            assert torch.equal(image[j], part["photo"][j])  # not re-rendered
            _check_pair(root, renders[base], base, image[j], part["svbrdf"][j])
            seen.add(base)
    assert seen == {"a0", "a1"}


def test_the_lifted_render_is_the_render_of_the_lifted_maps_and_the_targets_stay_stored(data):
    from surfacenet_cli.conventions import CHANNEL_SLICES
    from surfacenet_cli.training.datasets import lift_roughness
    from surfacenet_cli.training.seeding import step_generator
    from surfacenet_cli.training.stream import _render_inputs

    root, _ = data
    rough = CHANNEL_SLICES["roughness"]
    plain, lifted = stream(root), stream(root, authors_share=1.0)
    for step in (0, 7):
        before, part = plain.materials(step, 8, 0), lifted.materials(step, 8, 0)
        assert torch.equal(part["svbrdf"], before["svbrdf"])  # targets: the stored maps, same draws
        des19 = torch.tensor([not n.startswith("procedural") for n in part["names"]])
        assert torch.equal(part["roughness_offset"] > 0, des19)
        maps = lift_roughness(part["svbrdf"], part["roughness_offset"])
        r = part["svbrdf"][:, rough].double()
        o = part["roughness_offset"].double()[:, None, None, None]
        torch.testing.assert_close(maps[:, rough].double(), o + (1 - o) * r, atol=1e-7, rtol=0)
        assert torch.equal(maps[~des19], part["svbrdf"][~des19])
        assert bool((maps[des19][:, rough] >= 0.05 - 1e-7).all())
        expected = _render_inputs(maps, step_generator(0, step, 0, "scene"), {})[0]
        image = lifted.render(part)["image"]
        assert torch.equal(image, expected)
        assert not torch.equal(image[des19], plain.render(before)["image"][des19])  # the lift shows


def test_loader_workers_and_device_side_rendering_give_the_same_batches(data):
    from surfacenet_cli.training.stream import _Steps

    root, _ = data
    s = stream(root, authors_share=0.5, stored_photo_share=0.5)
    inline = list(s.loader(3, 6, 8, 0, workers=0))
    workers = list(s.loader(3, 6, 8, 0, workers=1))
    # Maps made apart from the rendering (the GPU path: workers make the maps, finish renders).
    steps = _Steps(s, 3, 6, 8, 0, render=False)
    apart = [s.finish(steps[i]) for i in range(len(steps))]
    assert any("+stored" in n for b in inline for n in b.names) and any("+authors" in n for b in inline for n in b.names)
    for a, b, c in zip(inline, workers, apart, strict=True):
        assert a.names == b.names == c.names
        assert torch.equal(a.svbrdf, b.svbrdf) and torch.equal(a.svbrdf, c.svbrdf)
        assert torch.equal(a.image, b.image) and torch.equal(a.image, c.image)


def test_option_errors(data, tmp_path):
    from surfacenet_cli.errors import DatasetError, InputError

    root, _ = data
    for options, match in (({"authors_share": 1.5}, "authors_share must be a share"),
                           ({"stored_photo_share": -0.1}, "stored_photo_share must be a share"),
                           ({"roughness_offset": 1.0}, "roughness_offset must be in")):
        with pytest.raises(InputError, match=match):
            tc.validate(config(root, **options))
    cfg = config(root)
    cfg["data"]["sources"][0]["authors_share"] = 0.5
    with pytest.raises(InputError, match="only apply to a deschaintre source"):
        tc.validate(cfg)
    from surfacenet_cli.training.stream import DataStream

    no_split = config(root, stored_photo_share=0.3)
    no_split["data"]["split_file"] = None
    with pytest.raises(InputError, match="needs a split file with train names"):
        DataStream(no_split, rank=0, device=torch.device("cpu"))
    with pytest.raises(DatasetError, match="no authors' render of a training strip"):
        stream(root, stored_photo_share=0.3, input_path=str(tmp_path))


def test_stored_photo_samples_keep_their_relief_and_albedo_and_the_others_their_draws(data):
    from surfacenet_cli.conventions import CHANNEL_SLICES

    root, renders = data
    sl = CHANNEL_SLICES["normal"]

    def part(augment: dict, **des19) -> dict:
        cfg = config(root, **des19)
        cfg["data"]["augment"].update(augment)
        from surfacenet_cli.training.stream import DataStream

        return DataStream(tc.validate(cfg), rank=0, device=torch.device("cpu")).materials(2, 8, 0)

    for augment in ({"flat_normals": 1.0}, {"albedo_gain": [0.5, 2.0], "albedo_saturation": [0.5, 1.5]},
                    {"roughness_shift": [-1.5, 1.5]}):
        plain, stored = part(augment), part(augment, stored_photo_share=1.0)
        assert bool(stored["stored"].any()) and not bool(stored["stored"].all())
        for j, is_stored in enumerate(stored["stored"].tolist()):
            if is_stored:  # the maps the photo shows, neither flattened nor recoloured
                base = stored["names"][j].split("+")[0]
                _check_pair(root, renders[base], base, stored["photo"][j], stored["svbrdf"][j])
                assert stored["names"][j] == f"{base}+stored"
            else:  # as without stored photos: the same draws
                assert torch.equal(stored["svbrdf"][j], plain["svbrdf"][j])
                assert stored["names"][j] == plain["names"][j]
        if "flat_normals" in augment:
            assert all(n.endswith("+flat") for n, s in zip(stored["names"], stored["stored"], strict=True) if not s)
            assert bool((plain["svbrdf"][:, sl.start + 2] == 1).all())
