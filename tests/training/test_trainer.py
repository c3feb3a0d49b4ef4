"""The training loop: learning, the adversarial and real-photo terms, resume equivalence, Ctrl-C,
checkpoints, configs and `surfacenet train`.

Runs on tiny generators (the ``tiny-test`` preset: a few thousand parameters, 64² crops, batch 2)
and tiny data written to tmp_path; nothing here reads ../shared.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from surfacenet_cli.errors import InputError, ModelError
from surfacenet_cli.training import config as tc
from surfacenet_cli.training import step as ts
from surfacenet_cli.training.checkpoint import load_checkpoint, save_checkpoint, slim_checkpoint
from surfacenet_cli.training.seeding import derive_seed
from surfacenet_cli.training.step import lr_factor
from surfacenet_cli.training.stream import ProceduralPool
from surfacenet_cli.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------------ helpers


def write_png(path: Path, values: np.ndarray) -> None:
    values = np.atleast_3d(values)
    codes = np.round(np.clip(values, 0, 1) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(codes.shape[1], codes.shape[0], codes.shape[2], "uint8")
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec) and out.write_image(codes)
    out.close()


def make_data(root: Path, size: int = 64) -> Path:
    """A tiny data root: 3 pbr-style material folders, 2 Deschaintre strips (+1 input strip with an
    authors' render), 3 real photos and a split file. Returns the split file."""
    rng = np.random.default_rng(0)
    for i in range(3):
        folder = root / "pbr" / f"mat{i}"
        folder.mkdir(parents=True)
        write_png(folder / "basecolor.png", rng.uniform(0.1, 0.9, (size, size, 3)))
        n = np.concatenate([rng.uniform(-0.3, 0.3, (size, size, 2)), np.ones((size, size, 1))], -1)
        write_png(folder / "normal.png", (n / np.linalg.norm(n, axis=-1, keepdims=True) + 1) / 2)
        write_png(folder / "roughness.png", rng.uniform(0.2, 0.9, (size, size, 1)))
    for sub, tiles, names in (("gt", 4, ("s0", "s1")), ("input", 5, ("s1",))):
        (root / "des19" / sub).mkdir(parents=True)
        for name in names:
            # gt: [normal | diffuse | roughness | specular]; input: 5 renders, the first one used.
            strip = rng.uniform(0.05, 0.95, (size, size * tiles, 3))
            if sub == "gt":
                strip[:, :size] = (0.5, 0.5, 1.0)  # flat normal tile
            write_png(root / "des19" / sub / f"{name}.png", strip)
    (root / "real" / "a").mkdir(parents=True)
    for i in range(3):
        write_png(root / "real" / "a" / f"photo{i}.png", rng.uniform(0, 1, (size + 16 * i, size + 8, 3)))
    split = {"validation": {"des19": ["s1"], "pbr": ["mat2"]},
             "train": {"des19": ["s0"], "pbr": ["mat0", "mat1"]},
             "real_holdout": ["a/photo2.png"]}
    (root / "split.json").write_text(json.dumps(split))
    return root / "split.json"


def tiny(**changes) -> dict:
    """The tiny-test preset (procedural only, no real photos, no validation) with changes."""
    cfg = tc.preset("tiny-test")
    return tc.merge(cfg, changes)


def with_data(root: Path, **changes) -> dict:
    split = make_data(root)
    data = {
        "root": str(root),
        "split_file": str(split),
        "sources": [
            {"type": "procedural", "weight": 1.0, "pool_size": 2, "resolution": 64, "refresh_every": 2},
            {"type": "material_folder", "path": "pbr", "weight": 1.0, "split": "pbr"},
            {"type": "deschaintre", "path": "des19/gt", "weight": 1.0, "split": "des19"},
        ],
        "real_photos": [{"path": "real", "weight": 1.0}],
    }
    return tiny(data=data, **changes)


def weights(trainer: Trainer) -> dict[str, torch.Tensor]:
    out = {f"g.{k}": v.detach().clone() for k, v in trainer.generator.state_dict().items()}
    if trainer.discriminator is not None:
        out.update({f"d.{k}": v.detach().clone() for k, v in trainer.discriminator.state_dict().items()})
    return out


pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------ learning


def test_thirty_steps_lower_l_sup_on_a_fixed_batch(tmp_path):
    cfg = tiny(steps=30, loss={"adversarial": False})
    trainer = Trainer(cfg, tmp_path / "run")
    fixed = trainer.data.batch(10**6, 4, 0)  # a batch the run never draws

    def l_sup() -> float:
        from surfacenet_cli.training.losses import supervised_loss

        with torch.no_grad():
            trainer.generator.train()  # batch statistics: what the steps optimised
            pred = trainer.forward(fixed, adversarial=False)["pred"]
            return float(supervised_loss(pred, fixed.svbrdf)[0])

    before = l_sup()
    result = trainer.run()
    after = l_sup()
    assert result.step == 30 and not result.interrupted
    # L_sup starts near 3 (four maps, L1 + 0.84 (1 - MS-SSIM) each); 30 Adam steps at 1e-3 must
    # take a real bite out of it, not a fluctuation.
    assert after < 0.85 * before, (before, after)
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == list(range(1, 31))
    assert all({"sup", "lr", "seconds", "total"} <= set(r) for r in lines)


def _grad_norm(module: torch.nn.Module) -> float:
    return float(sum(p.grad.abs().sum() for p in module.parameters() if p.grad is not None))


def test_adversarial_and_real_photo_terms_reach_the_generator(tmp_path):
    cfg = with_data(tmp_path / "data")
    trainer = Trainer(cfg, tmp_path / "run")
    batch = trainer.data.batch(0, 2, 2)
    assert batch.real is not None and batch.real.shape == (2, 3, 64, 64)
    trainer.generator.train()
    fwd = trainer.forward(batch)
    assert fwd["pred_real"] is not None and fwd["pred_real"].shape == (2, 10, 64, 64)
    l_sup, terms = trainer.generator_terms(batch, fwd)
    assert {"adv_syn", "adv_real"} <= set(terms)
    norms = {}
    for name, term in (("sup", l_sup), ("adv_syn", terms["adv_syn"]), ("adv_real", terms["adv_real"])):
        trainer.generator.zero_grad(set_to_none=True)
        trainer.discriminator.zero_grad(set_to_none=True)
        term.backward(retain_graph=True)
        norms[name] = _grad_norm(trainer.generator)
        # The G step never trains D.
        assert _grad_norm(trainer.discriminator) == 0.0
    assert all(v > 0 for v in norms.values()), norms

    # The real-photo term depends on the real photos only through G's outputs for them:
    # its gradient w.r.t. those outputs is non-zero, w.r.t. the synthetic outputs zero.
    pred = fwd["pred"].detach().requires_grad_(True)
    pred_real = fwd["pred_real"].detach().requires_grad_(True)
    _, t2 = trainer.generator_terms(batch, {**fwd, "pred": pred, "pred_real": pred_real})
    g_syn, g_real = torch.autograd.grad(t2["adv_real"], [pred, pred_real], allow_unused=True)
    assert g_syn is None or float(g_syn.abs().sum()) == 0.0
    assert float(g_real.abs().sum()) > 0.0


def test_discriminator_step_separates_ground_truth_from_outputs(tmp_path):
    cfg = tiny(optimizer={"lr": 2e-3})
    trainer = Trainer(cfg, tmp_path / "run")
    batch = trainer.data.batch(0, 2, 0)
    with torch.no_grad():
        fwd = trainer.forward(batch)
    for _ in range(15):
        trainer.opt_d.zero_grad(set_to_none=True)
        trainer.discriminator_loss(batch, fwd).backward()
        trainer.opt_d.step()
    trainer.discriminator.eval()
    with torch.no_grad():
        real = trainer.discriminator(batch.svbrdf, fwd["x_syn"]).mean()
        fake = trainer.discriminator(fwd["pred"], fwd["x_syn"]).mean()
    assert float(real) > float(fake) + 0.5


def test_real_stream_off_and_adversarial_off(tmp_path):
    cfg = with_data(tmp_path / "data", loss={"real_stream": False})
    trainer = Trainer(cfg, tmp_path / "a")
    assert trainer.data.photos is None
    losses = trainer.train_step(trainer.data.batch(0, 2, 2))
    assert "adv_syn" in losses and "adv_real" not in losses
    off = Trainer(tiny(loss={"adversarial": False}), tmp_path / "b")
    assert off.discriminator is None and off.opt_d is None
    losses = off.train_step(off.data.batch(0, 2, 2))
    assert "adv" not in losses and "d" not in losses and losses["total"] == losses["sup"]


def test_adversarial_start_delays_the_adversarial_term(tmp_path):
    trainer = Trainer(tiny(loss={"adversarial_start": 2}), tmp_path / "run")
    d0 = weights(trainer)
    trainer.run(stop_at=2)
    after = weights(trainer)
    assert all(torch.equal(d0[k], after[k]) for k in d0 if k.startswith("d."))
    trainer.run(stop_at=3)
    assert any(not torch.equal(after[k], v) for k, v in weights(trainer).items() if k.startswith("d."))


# ------------------------------------------------------------------------------ determinism


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    torch.use_deterministic_algorithms(True)
    try:
        cfg = with_data(tmp_path / "data", steps=6, deterministic=True,
                        schedule={"type": "cosine", "warmup_steps": 2},
                        checkpoint={"every": 100})
        straight = Trainer(cfg, tmp_path / "straight")
        straight.run()
        a = weights(straight)

        first = Trainer(cfg, tmp_path / "split")
        result = first.run(stop_at=3)
        assert result.step == 3 and result.checkpoint == tmp_path / "split" / "last.pt"
        del first
        second = Trainer(cfg, tmp_path / "split", resume=tmp_path / "split" / "last.pt")
        assert second.step == 3
        second.run()
        b = weights(second)
    finally:
        torch.use_deterministic_algorithms(False)
    assert a.keys() == b.keys()
    diff = {k: float((a[k].double() - b[k].double()).abs().max()) for k in a if not torch.equal(a[k], b[k])}
    assert not diff, diff
    # The interrupted run's log has every step once.
    steps = [json.loads(x)["step"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 7))


def test_slim_checkpoint_is_smaller_and_resumes_the_same_schedule(tmp_path):
    cfg = with_data(tmp_path / "data", steps=4, checkpoint={"every": 100})
    first = Trainer(cfg, tmp_path / "run")
    first.run(stop_at=2)
    full = load_checkpoint(tmp_path / "run" / "last.pt")
    slim_path = save_checkpoint(slim_checkpoint(full), tmp_path / "slim.pt")
    assert slim_path.stat().st_size < 0.6 * (tmp_path / "run" / "last.pt").stat().st_size
    slim = load_checkpoint(slim_path)
    assert slim["optimizers"] is None
    assert all(torch.equal(slim["generator"][k], v) for k, v in full["generator"].items())
    resumed = Trainer(cfg, tmp_path / "resumed", resume=slim_path)
    assert resumed.step == 2
    before = weights(resumed)
    result = resumed.run()
    assert result.step == 4
    assert any(not torch.equal(before[k], v) for k, v in weights(resumed).items())


def test_procedural_pool_is_a_function_of_the_step():
    kwargs = {"pool_size": 3, "resolution": 32, "refresh_every": 2, "crop_size": 32}
    walked = ProceduralPool(7, 0, **kwargs)
    for step in range(0, 14):
        walked.advance(step)
    jumped = ProceduralPool(7, 0, **kwargs)
    jumped.advance(13)
    assert walked.names == jumped.names
    assert all(torch.equal(a, b) for a, b in zip(walked.slots, jumped.slots, strict=True))
    # 13 // 2 = 6 refresh events over 3 slots: every slot was made at generation 2.
    assert jumped.generations == [2, 2, 2]
    assert walked.generated == 3 + 6 and jumped.generated == 3
    other_rank = ProceduralPool(7, 1, **kwargs)
    other_rank.advance(13)
    assert set(other_rank.names).isdisjoint(jumped.names)


def test_data_stream_is_a_function_of_seed_step_and_rank(tmp_path):
    cfg = with_data(tmp_path / "data")
    a = Trainer(cfg, tmp_path / "a").data
    b = Trainer(cfg, tmp_path / "b").data
    x, y = a.batch(5, 2, 2), b.batch(5, 2, 2)
    assert torch.equal(x.svbrdf, y.svbrdf) and torch.equal(x.image, y.image) and torch.equal(x.real, y.real)
    assert not torch.equal(a.batch(6, 2, 2).image, x.image)
    assert derive_seed(0, 5, 0, "data") != derive_seed(0, 5, 1, "data")


def test_split_keeps_validation_and_holdout_out_of_training(tmp_path):
    cfg = with_data(tmp_path / "data")
    data = Trainer(cfg, tmp_path / "run").data
    names = {tuple(sorted(s.names)) for s in data.sources if not isinstance(s, ProceduralPool)}
    assert names == {("mat0", "mat1"), ("s0",)}
    assert sorted(data.photos.names) == ["photo0", "photo1"]


# ------------------------------------------------------------------------------ schedule


def test_lr_schedule_values():
    warm = {"type": "cosine", "warmup_steps": 4, "min_lr_ratio": 0.1}
    assert [lr_factor(s, warm, 14) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, warm, 14) == pytest.approx(1.0)
    assert lr_factor(9, warm, 14) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way through the cosine
    assert lr_factor(14, warm, 14) == pytest.approx(0.1)
    step = {"type": "step", "milestones": [3, 6], "gamma": 0.5}
    assert [lr_factor(s, step, 10) for s in (0, 2, 3, 5, 6, 9)] == [1, 1, 0.5, 0.5, 0.25, 0.25]
    assert lr_factor(100, {"type": "constant"}, 10) == 1.0


def test_learning_rate_follows_the_schedule_in_a_run(tmp_path):
    cfg = tiny(steps=4, schedule={"type": "cosine", "warmup_steps": 2, "min_lr_ratio": 0.0},
               optimizer={"lr": 1e-3})
    Trainer(cfg, tmp_path / "run").run()
    lrs = [json.loads(x)["lr"] for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    # Warm-up 1/2, 2/2 of the base rate, then the cosine from 1 at step 2 towards 0 at step 4.
    assert lrs == pytest.approx([5e-4, 1e-3, 1e-3, 1e-3 * 0.5 * (1 + np.cos(np.pi * 0.5))], abs=1e-12)


# ------------------------------------------------------------------------------ checkpoints


def test_checkpoint_contents_and_init_from(tmp_path):
    from surfacenet_cli.training.networks import build_generator

    trainer = Trainer(tiny(steps=2), tmp_path / "run")
    trainer.run()
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert {"generator", "generator_config", "discriminator", "optimizers", "schedulers", "step", "rng",
            "config", "metrics"} <= set(state)
    assert state["step"] == 2 and set(state["optimizers"]) == {"generator", "discriminator"}
    assert {"python", "numpy", "torch", "cuda", "data"} <= set(state["rng"])
    g = build_generator(state["generator_config"])
    g.load_state_dict(state["generator"])  # the config alone rebuilds the architecture
    assert not list(tmp_path.glob("run/.*tmp"))  # no temp files left behind
    # --init-from: generator weights only; step, optimisers and D start fresh.
    fresh = Trainer(tiny(steps=2, seed=5), tmp_path / "other", init_from=tmp_path / "run" / "last.pt")
    assert fresh.step == 0
    for k, v in fresh.generator.state_dict().items():
        assert torch.equal(v, state["generator"][k]), k
    assert not fresh.opt_g.state
    with pytest.raises(ModelError, match="do not fit"):
        Trainer(tiny(generator={"stem": 16}), tmp_path / "x", init_from=tmp_path / "run" / "last.pt")


def test_init_from_a_checkpoint_without_encoder_skips(tmp_path):
    """--init-from a generator without encoder skips into one with them: the old weights land in
    their slices, the new decoder inputs start at zero, and training moves them."""
    from surfacenet_cli.training.networks import build_generator, generator_config

    config = tc.load_config(preset_name="compact-cpu", overrides=["generator.encoder_skips=true"])
    assert generator_config(config["generator"]).encoder_skips
    assert config["generator"] == {"name": "compact", "aspp_image_pooling": False, "light_channels": 3,
                                   "encoder_skips": True}

    torch.manual_seed(8)
    plain = tiny()["generator"]
    old = build_generator(plain)
    save_checkpoint({"generator": old.state_dict(), "generator_config": old.config, "step": 7}, tmp_path / "old.pt")
    trainer = Trainer(tiny(steps=2, generator={"encoder_skips": True}), tmp_path / "run", init_from=tmp_path / "old.pt")
    gen = trainer.generator
    state = {k: v.detach().clone() for k, v in gen.state_dict().items()}
    for key, value in old.state_dict().items():
        width = gen.grown_inputs.get(key)
        assert torch.equal(state[key] if width is None else state[key][:width], value), key
    for key, width in gen.grown_inputs.items():
        assert float(state[key][width:].abs().max()) == 0.0
    trainer.run()
    after = gen.state_dict()
    for key, width in gen.grown_inputs.items():
        assert after[key][width:].abs().max() > 0, key
    # Any other difference still fails as before.
    with pytest.raises(ModelError, match="do not fit"):
        Trainer(tiny(generator={"encoder_skips": True, "stem": 16}), tmp_path / "x", init_from=tmp_path / "old.pt")


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint({"generator": {}, "generator_config": {}, "step": 1}, path)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint({"generator": {}, "generator_config": {}, "step": 2}, path)
    assert load_checkpoint(path)["step"] == 1  # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_bad_checkpoints_give_one_line_errors(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="junk.pt: cannot read checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(ModelError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


# ------------------------------------------------------------------------------ validation


def test_validation_metrics_and_contact_sheet(tmp_path):
    cfg = with_data(tmp_path / "data", steps=2, validation={"every": 2, "datasets": ["des19", "pbr"], "size": 64,
                                                            "snapshot_items": 3})
    trainer = Trainer(cfg, tmp_path / "run")
    assert trainer.validation.names == ["flash/des19/s1", "flash/pbr/mat2", "natural/des19/s1", "natural/pbr/mat2"]
    # des19 under flash: the first tile of the input strip (the authors' render), as stored.
    spec_in = oiio.ImageInput.open(str(tmp_path / "data" / "des19" / "input" / "s1.png"))
    tile = spec_in.read_image(0, 0, 0, 3, "float")[:, :64]
    spec_in.close()
    assert np.allclose(trainer.validation.images[0].permute(1, 2, 0).numpy(), tile, atol=1e-6)
    trainer.run()
    metrics = load_checkpoint(tmp_path / "run" / "last.pt")["metrics"]
    assert set(metrics) == {"flash", "natural", "score"}
    for lighting in ("flash", "natural"):
        assert set(metrics[lighting]) == {"all", "des19", "pbr"}
        for key in ("diffuse", "normal", "roughness", "specular", "rendering"):
            assert 0.0 < metrics[lighting]["all"][key] < 1.0
    assert metrics["score"] == pytest.approx((metrics["flash"]["all"]["rendering"]
                                              + metrics["natural"]["all"]["rendering"]) / 2, abs=1e-6)
    assert (tmp_path / "run" / "best.pt").is_file()
    sheet = oiio.ImageInput.open(str(tmp_path / "run" / "snapshots" / "step_0000002.png"))
    spec = sheet.spec()
    sheet.close()
    assert (spec.width, spec.height) == (9 * 64, 3 * 64)  # input | 4 predicted | 4 true, per item
    record = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    assert record["validation"]["score"] == metrics["score"]


def test_validation_tiled_at_the_trained_crop_scores_the_tiled_maps(tmp_path):
    """``validation.tile: "trained"``: the loop validates at its crop side (48 here, on 64² items),
    and the score is that of the tiled maps, not of whole-image ones."""
    from surfacenet_cli.training.validation import evaluate_generator

    cfg = with_data(tmp_path / "data", steps=2, crop_size=48,
                    validation={"every": 2, "datasets": ["des19", "pbr"], "size": 64, "tile": "trained"})
    trainer = Trainer(cfg, tmp_path / "run")
    trainer.run()
    metrics = trainer.metrics
    assert metrics["tile"] == [48, 12]
    g = trainer.inference_generator().eval()
    kw = {"device": trainer.device, "precision": trainer.precision}
    assert evaluate_generator(g, trainer.validation, tile=48, overlap=12, **kw)["score"] == metrics["score"]
    assert evaluate_generator(g, trainer.validation, **kw)["score"] != metrics["score"]


# ------------------------------------------------------------------------------ configs


@pytest.mark.parametrize(("amx", "avx512_bf16", "expected"), [
    (False, False, "fp32"), (True, False, "bf16"), (False, True, "bf16"), (True, True, "bf16")])
def test_auto_precision_is_bf16_only_on_cpus_with_native_bf16(monkeypatch, amx, avx512_bf16, expected):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
    cpu = torch.device("cpu")
    assert ts.resolve_precision("auto", cpu) == expected
    # Explicit choices are kept whatever the CPU has.
    assert ts.resolve_precision("bf16", cpu) == "bf16"
    assert ts.resolve_precision("fp32", cpu) == "fp32"
    # The autocast context follows the resolution.
    with ts.precision_ctx(cpu, "auto"):
        assert torch.is_autocast_enabled("cpu") == (expected == "bf16")
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        ts.resolve_precision("fp16", cpu)


def test_auto_precision_reads_the_cpu_flags_without_torch_probes(monkeypatch, tmp_path):
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported", raising=False)
    info = tmp_path / "cpuinfo"
    real_path = ts.Path
    monkeypatch.setattr(ts, "Path", lambda p: info if p == "/proc/cpuinfo" else real_path(p))
    info.write_text("flags : fpu sse avx2 fma\n")
    assert ts.resolve_precision("auto", torch.device("cpu")) == "fp32"
    info.write_text("flags : fpu avx2 avx512f amx_bf16 amx_tile\n")
    assert ts.resolve_precision("auto", torch.device("cpu")) == "bf16"


def test_trainer_resolves_auto_precision_and_keeps_auto_in_the_config(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    config = tc.load_config(preset_name="tiny-test", overrides=["precision=\"auto\"", "steps=2"])
    trainer = Trainer(config, tmp_path / "run")
    try:
        assert trainer.precision == "fp32" and trainer.gan.precision == "fp32"
        trainer.run()
    finally:
        trainer.close()
    assert load_checkpoint(tmp_path / "run" / "last.pt")["config"]["precision"] == "auto"


def test_presets_resolve_and_match_the_config_files():
    for name in tc.PRESETS:
        resolved = tc.preset(name)
        assert resolved["name"] == name
        path = REPO / "configs" / f"{name}.json"
        assert path.is_file(), f"configs/{name}.json missing"
        assert json.loads(path.read_text()) == resolved, f"configs/{name}.json differs from preset {name}"
        assert tc.load_config(path) == resolved
    paper = tc.preset("paper")
    assert (paper["batch_size"], paper["crop_size"], paper["optimizer"]["lr"]) == (6, 256, 4e-5)
    assert (paper["loss"]["alpha"], paper["loss"]["beta"], paper["loss"]["gan"]) == (0.2, 0.84, "standard")
    assert paper["loss"]["real_stream"] and paper["generator"]["name"] == "paper"


def test_config_errors_and_overrides(tmp_path):
    with pytest.raises(InputError, match=r"unknown config key 'loss.alpah'.*loss.alpha"):
        tc.load_config(preset_name="tiny-test", overrides=["loss.alpah=0.1"])
    with pytest.raises(InputError, match="unknown preset 'nope'; valid presets: .*paper"):
        tc.preset("nope")
    with pytest.raises(InputError, match="loss.gan must be one of standard, lsgan"):
        tc.load_config(preset_name="tiny-test", overrides=["loss.gan=wgan"])
    with pytest.raises(InputError, match="crop_size must be a multiple of 8"):
        tc.load_config(preset_name="tiny-test", overrides=["crop_size=60"])
    cfg = tc.load_config(preset_name="tiny-test", overrides=["loss.alpha=0.5", "name=abc", "generator.stem=4",
                                                             'data.sources=[{"type": "procedural"}]'])
    assert cfg["loss"]["alpha"] == 0.5 and cfg["name"] == "abc" and cfg["generator"]["stem"] == 4
    assert cfg["generator"]["name"] == "compact" and cfg["data"]["sources"] == [{"type": "procedural"}]
    (tmp_path / "c.json").write_text(json.dumps({"preset": "tiny-test", "steps": 7}))
    assert tc.load_config(tmp_path / "c.json")["steps"] == 7
    cfg = tc.load_config(preset_name="tiny-test", overrides=["loss.map_weights.normal=4"])
    assert cfg["loss"]["map_weights"] == {"diffuse": 1.0, "normal": 4, "roughness": 1.0, "specular": 1.0}
    with pytest.raises(InputError, match="unknown config key 'loss.map_weights.albedo'"):
        tc.load_config(preset_name="tiny-test", overrides=['loss.map_weights={"albedo": 1}'])
    with pytest.raises(InputError, match="loss.map_weights must map some of diffuse, normal.*-1"):
        tc.load_config(preset_name="tiny-test", overrides=["loss.map_weights.normal=-1"])
    odd = tc.preset("tiny-test")
    odd["loss"]["map_weights"] = {"albedo": 1.0}
    with pytest.raises(InputError, match="loss.map_weights must map"):
        tc.validate(odd)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="bad.json: not valid JSON"):
        tc.load_config(tmp_path / "bad.json")


# ------------------------------------------------------------------------------ CLI


def _cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "surfacenet_cli", "train", *args], capture_output=True,
                          text=True, env=env, cwd=kwargs.get("cwd", REPO), timeout=120)


def test_cli_trains_and_writes_a_checkpoint_export_can_read(tmp_path):
    from click.testing import CliRunner

    from surfacenet_cli.cli import main

    runner = CliRunner()
    out = tmp_path / "run"
    result = runner.invoke(main, ["train", "--preset", "tiny-test", "--steps", "3", "--out", str(out), "-q"])
    assert result.exit_code == 0, result.output
    state = load_checkpoint(out / "last.pt")
    assert state["step"] == 3 and state["config"]["name"] == "tiny-test"
    result = runner.invoke(main, ["train", "--resume", "--out", str(out), "--steps", "5", "-q"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(out / "last.pt")["step"] == 5
    # A checkpoint written before a config key existed resumes with the key's default, and the
    # key can be changed on resume.
    state = load_checkpoint(out / "last.pt")
    del state["config"]["loss"]["map_weights"]
    save_checkpoint(state, tmp_path / "old.pt")
    result = runner.invoke(main, ["train", "--resume", str(tmp_path / "old.pt"), "--out", str(tmp_path / "old"),
                                  "--steps", "6", "--set", "loss.map_weights.normal=2", "-q"])
    assert result.exit_code == 0, result.output
    resumed = load_checkpoint(tmp_path / "old" / "last.pt")
    assert resumed["step"] == 6 and resumed["config"]["loss"]["map_weights"]["normal"] == 2
    result = runner.invoke(main, ["train", "--preset", "tiny-test", "--set", "loss.alpah=1", "--out", str(out)])
    assert result.exit_code == 1 and "unknown config key 'loss.alpah'" in result.output
    assert "Traceback" not in result.output

    # `surfacenet export` reads the checkpoint (generator_config + weights) and verifies the graph.
    onnx_path = tmp_path / "model.onnx"
    result = runner.invoke(main, ["export", str(out / "last.pt"), "-o", str(onnx_path), "-q"])
    assert result.exit_code == 0, result.output
    assert onnx_path.is_file()


def test_ctrl_c_writes_a_checkpoint_and_exits_130(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # A loader worker too: a terminal's Ctrl-C signals the whole process group, workers included.
    proc = subprocess.Popen([sys.executable, "-m", "surfacenet_cli", "train", "--preset", "tiny-test",
                             "--steps", "100000", "--out", str(out), "--set", "checkpoint.every=1000000",
                             "--set", "data.num_workers=1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            start_new_session=True)
    log = out / "metrics.jsonl"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    assert not (out / "last.pt").exists()  # checkpoint.every is huge: only the stop writes one
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    state = load_checkpoint(out / "last.pt")
    assert state["step"] >= 2
    steps = [json.loads(x)["step"] for x in log.read_text().splitlines()]
    assert steps[-1] == state["step"]


def test_loader_workers_give_the_same_batches(tmp_path):
    cfg = with_data(tmp_path / "data")
    stream = Trainer(cfg, tmp_path / "run").data
    inline = list(stream.loader(3, 6, 2, 2, workers=0))
    workers = list(stream.loader(3, 6, 2, 2, workers=2))
    assert len(inline) == len(workers) == 3
    for a, b in zip(inline, workers, strict=True):
        assert a.names == b.names
        assert torch.equal(a.svbrdf, b.svbrdf) and torch.equal(a.image, b.image) and torch.equal(a.real, b.real)


def test_divergence_stops_with_a_clear_error_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    trainer = Trainer(tiny(steps=4, checkpoint={"every": 1}), tmp_path / "run")
    trainer.run(stop_at=2)
    good = load_checkpoint(tmp_path / "run" / "last.pt")
    real_step = Trainer.train_step

    def poisoned(self, batch):
        batch.svbrdf[:] = float("nan")
        return real_step(self, batch)

    monkeypatch.setattr(Trainer, "train_step", poisoned)
    with pytest.raises(ModelError, match="training diverged at step 3: .* is nan"):
        trainer.run()
    after = load_checkpoint(tmp_path / "run" / "last.pt")
    assert after["step"] == 2
    assert all(torch.equal(v, after["generator"][k]) for k, v in good["generator"].items())


def test_checkpoint_without_image_pooling_resumes_the_run(tmp_path):
    from surfacenet_cli.training.checkpoint import without_image_pooling

    Trainer(tiny(steps=4), tmp_path / "a").run()
    state = load_checkpoint(tmp_path / "a" / "last.pt")
    converted = without_image_pooling(state)
    assert converted["generator_config"]["aspp_image_pooling"] is False
    assert converted["config"]["generator"]["aspp_image_pooling"] is False
    assert converted["optimizers"] is None and converted["step"] == 4
    assert not any(".convs.4." in k for k in converted["generator"])
    save_checkpoint(converted, tmp_path / "np.pt")
    trainer = Trainer(tc.validate(tc.merge(tc.DEFAULTS, converted["config"]) | {"steps": 6}), tmp_path / "b",
                      resume=tmp_path / "np.pt")
    trainer.run()
    assert load_checkpoint(tmp_path / "b" / "last.pt")["step"] == 6
    with pytest.raises(ModelError, match="no ASPP image pooling"):
        without_image_pooling(converted)


def test_rendering_loss_term_is_logged_and_reaches_the_generator(tmp_path):
    plain = Trainer(tiny(steps=1), tmp_path / "a")
    with_render = Trainer(tiny(steps=1, loss={"rendering_weight": 1.0, "adversarial": False}), tmp_path / "b")
    batch = with_render.data.batch(0, 2, 2)
    fwd = with_render.forward(batch)
    l_all, terms = with_render.supervised_terms(batch, fwd)
    l_sup, plain_terms = plain.supervised_terms(batch, fwd)
    assert "render" in terms and "render" not in plain_terms
    assert l_all.item() == pytest.approx(l_sup.item() + terms["render"].item(), rel=1e-5)
    assert with_render.train_step(batch)["render"] > 0
    with pytest.raises(InputError, match="rendering_weight must be >= 0"):
        tc.load_config(preset_name="tiny-test", overrides=["loss.rendering_weight=-1"])


def test_augment_ranges_are_validated():
    for key, value in (("albedo_gain", "[2, 1]"), ("albedo_saturation", "[0, 1]"), ("scale_range", "[1]")):
        with pytest.raises(InputError, match=f"data.augment.{key} must be"):
            tc.load_config(preset_name="tiny-test", overrides=[f"data.augment.{key}={value}"])


def test_a_fresh_run_starts_unreachable_atrous_taps_at_zero(tmp_path):
    """Rates 12/24/36 on 64² crops (8×8 features): every off-centre tap only reads padding, so a
    new run starts them at 0 (and they stay there); a 256² crop (32×32) keeps rates 12 and 24."""
    for crop, zeroed in ((64, {1, 2, 3}), (256, {3})):
        cfg = tc.load_config(preset_name="tiny-test", overrides=[f"crop_size={crop}", "validation.every=0",
                                                                 "generator.aspp_rates=[12, 24, 36]"])
        trainer = Trainer(cfg, tmp_path / f"run{crop}")
        state = trainer.generator.state_dict()
        for i in (1, 2, 3):
            outer = state[f"aspp.0.convs.{i}.0.weight"].clone()
            outer[..., 1, 1] = 0
            assert (float(outer.abs().max()) == 0) == (i in zeroed), (crop, i)


def test_averaged_checkpoint_is_the_float64_mean_of_the_generators(tmp_path):
    from surfacenet_cli.training.checkpoint import averaged_checkpoint
    from surfacenet_cli.training.networks import build_generator

    config = tc.preset("tiny-test")["generator"]
    states = []
    for seed in range(3):
        torch.manual_seed(seed)
        gen = build_generator(config)
        with torch.no_grad():  # distinct BN statistics too, so they are averaged as well
            gen.train()(torch.rand(2, 3, 32, 32) * 2 - 1)
        states.append({"generator": gen.state_dict(), "generator_config": dict(gen.config), "step": 100 * (seed + 1),
                       "optimizers": ["moments"], "config": {"crop_size": 64}})
    out = averaged_checkpoint(states)
    assert out["averaged_steps"] == [100, 200, 300] and out["step"] == 300 and out["optimizers"] is None
    for key, value in out["generator"].items():
        parts = [s["generator"][key] for s in states]
        if value.is_floating_point():
            expected = (parts[0].double() + parts[1].double() + parts[2].double()) / 3
            torch.testing.assert_close(value.double(), expected, atol=1e-7, rtol=0)
        else:
            assert torch.equal(value, parts[-1])
    # The mean of one network with itself is that network.
    same = averaged_checkpoint([states[0], states[0]])
    for key, value in same["generator"].items():
        torch.testing.assert_close(value, states[0]["generator"][key], atol=1e-7, rtol=0)
    path = save_checkpoint(out, tmp_path / "avg.pt")
    build_generator(config).load_state_dict(load_checkpoint(path)["generator"])
    other = {**states[0], "generator_config": {**states[0]["generator_config"], "stem": 16}}
    with pytest.raises(ModelError, match="different generator architectures"):
        averaged_checkpoint([states[1], other])
    # A config written before a field existed (here encoder_skips) means its default: same architecture.
    older = {**states[0], "generator_config": {k: v for k, v in states[0]["generator_config"].items()
                                               if not k.startswith("encoder_skip")}}
    assert averaged_checkpoint([older, states[1]])["averaged_steps"] == [100, 200]
    skips = {**states[0], "generator_config": {**states[0]["generator_config"], "encoder_skips": True}}
    with pytest.raises(ModelError, match="different generator architectures"):
        averaged_checkpoint([states[1], skips])
    with pytest.raises(ModelError, match="nothing to average"):
        averaged_checkpoint([])


def test_normal_remixing_changes_only_the_normals_of_the_chosen_share():
    from surfacenet_cli.conventions import CHANNEL_SLICES
    from surfacenet_cli.training.stream import DataStream

    def part(**augment):
        cfg = tc.load_config(preset_name="tiny-test",
                             overrides=[f"data.augment.{k}={v}" for k, v in augment.items()])
        return DataStream(cfg, rank=0, device=torch.device("cpu")).materials(3, 8, 0)

    sl = CHANNEL_SLICES["normal"]
    keep = torch.ones(10, dtype=torch.bool)
    keep[sl] = False
    plain = part()
    assert torch.equal(part(swap_normals=0.0, flat_normals=0.0)["svbrdf"], plain["svbrdf"])
    flat = part(flat_normals=1.0)
    assert torch.equal(flat["svbrdf"][:, keep], plain["svbrdf"][:, keep])
    up = torch.zeros_like(flat["svbrdf"][:, sl])
    up[:, 2] = 1.0
    assert torch.equal(flat["svbrdf"][:, sl], up)
    assert all(name.endswith("+flat") for name in flat["names"])
    swapped = part(swap_normals=1.0)
    assert torch.equal(swapped["svbrdf"][:, keep], plain["svbrdf"][:, keep])
    normals = swapped["svbrdf"][:, sl]
    torch.testing.assert_close(normals.norm(dim=1), torch.ones_like(normals[:, 0]), atol=1e-3, rtol=0)  # float16 pool
    assert all("+normals:" in name for name in swapped["names"])
    # A donor is a separate draw: most samples end up with relief other than their own.
    differs = [not torch.equal(a, b) for a, b in zip(normals, plain["svbrdf"][:, sl], strict=True)]
    assert sum(differs) >= 6
    half = part(swap_normals=0.3, flat_normals=0.2)
    assert torch.equal(half["svbrdf"][:, keep], plain["svbrdf"][:, keep])
    for key, value in (("swap_normals", "1.5"), ("flat_normals", "-0.1")):
        with pytest.raises(InputError, match="swap_normals and flat_normals must be shares"):
            tc.load_config(preset_name="tiny-test", overrides=[f"data.augment.{key}={value}"])
    with pytest.raises(InputError, match="sum <= 1"):
        tc.load_config(preset_name="tiny-test", overrides=["data.augment.swap_normals=0.6",
                                                            "data.augment.flat_normals=0.6"])


def test_roughness_shift_moves_each_samples_roughness_by_one_logit_offset_in_range():
    from surfacenet_cli.conventions import CHANNEL_SLICES
    from surfacenet_cli.training.stream import DataStream

    def part(shift):
        cfg = tc.load_config(preset_name="tiny-test", overrides=[f"data.augment.roughness_shift={shift}"])
        return DataStream(cfg, rank=0, device=torch.device("cpu")).materials(5, 8, 0)

    sl = CHANNEL_SLICES["roughness"]
    keep = torch.ones(10, dtype=torch.bool)
    keep[sl] = False
    plain, shifted = part("[0, 0]"), part("[-1.5, 1.5]")
    assert torch.equal(shifted["svbrdf"][:, keep], plain["svbrdf"][:, keep]) and shifted["names"] == plain["names"]
    # float64 reference: logit(r') - logit(r) is one number per sample, inside the range.
    r0 = plain["svbrdf"][:, sl].double().clamp(1e-3, 1 - 1e-3)
    r1 = shifted["svbrdf"][:, sl].double()
    inside = (r0 > 0.02) & (r0 < 0.98)
    offsets = []
    for a, b, m in zip(r0, r1, inside, strict=True):
        d = (torch.logit(b) - torch.logit(a))[m]
        assert d.numel() > 100 and float(d.max() - d.min()) < 1e-3
        offsets.append(float(d.mean()))
    assert all(-1.5 - 1e-3 <= t <= 1.5 + 1e-3 for t in offsets) and max(offsets) - min(offsets) > 0.5
    assert float(r1.min()) > 0 and float(r1.max()) < 1
    with pytest.raises(InputError, match="roughness_shift must be"):
        tc.load_config(preset_name="tiny-test", overrides=["data.augment.roughness_shift=[1, -1]"])


def test_shift_roughness_is_a_monotone_logit_shift():
    from surfacenet_cli.conventions import CHANNEL_SLICES
    from surfacenet_cli.training.datasets import shift_roughness

    maps = torch.rand(2, 10, 8, 8, dtype=torch.float64)
    sl = CHANNEL_SLICES["roughness"]
    out = shift_roughness(maps, torch.tensor([0.0, 2.0], dtype=torch.float64))
    torch.testing.assert_close(out[0], maps[0].clone().index_put_((torch.tensor([sl.start]),),
                                                                  maps[0, sl].clamp(1e-3, 1 - 1e-3)))
    r = maps[1, sl].clamp(1e-3, 1 - 1e-3).numpy()
    expected = 1 / (1 + (1 - r) / r * np.exp(-2.0))  # sigmoid(logit(r) + 2), written out
    np.testing.assert_allclose(out[1, sl].numpy(), expected, rtol=1e-12)
    assert torch.equal(out[:, :sl.start], maps[:, :sl.start]) and torch.equal(out[:, sl.stop:], maps[:, sl.stop:])


# ------------------------------------------------------------------------------ weight average


def test_weight_average_follows_the_float64_recurrence(tmp_path):
    decay = 0.6
    # ema_bn_batches 0: the average's BatchNorm statistics are the trained network's, copied.
    trainer = Trainer(tiny(steps=40, ema_decay=decay, ema_bn_batches=0, loss={"adversarial": False}), tmp_path / "run")
    expected = {k: v.detach().double().clone() for k, v in trainer.generator.state_dict().items()}
    for step in range(40):
        trainer.train_step(trainer.data.batch(step, 2, 2))
        d = min(decay, (1 + step) / (10 + step))  # warm-up: 0.1, 0.18, ... then 0.6 from step 13
        for k, v in trainer.generator.state_dict().items():
            if v.is_floating_point() and k in dict(trainer.generator.named_parameters()):
                expected[k] = d * expected[k] + (1 - d) * v.detach().double()
            else:  # buffers follow the trained network
                expected[k] = v.detach().double().clone()
    got = trainer.ema.state_dict()
    assert got.keys() == expected.keys()
    for k, v in got.items():
        assert torch.allclose(v.double(), expected[k], atol=1e-6), k
    assert trainer.ema_updates == 40 and trainer.ema_decay_now() == decay
    # The average lags the weights.
    assert any(not torch.equal(v, trainer.generator.state_dict()[k]) for k, v in got.items())


def test_weight_average_statistics_are_its_own_on_the_last_inputs(tmp_path):
    import copy

    keep = 3
    trainer = Trainer(tiny(steps=8, ema_decay=0.6, ema_bn_batches=keep), tmp_path / "run")
    gan = trainer.gan
    inputs = []
    for step in range(5):
        batch = trainer.data.batch(step, 2, 2)
        trainer.train_step(batch)
        with_real = gan.adversarial_active(step) and batch.real is not None
        inputs.append((torch.cat([batch.image, batch.real]) if with_real else batch.image) * 2 - 1)
    assert len(gan.recent_inputs) == keep
    ema_weights = {k: v.clone() for k, v in gan.ema.state_dict().items()}
    rng = torch.get_rng_state()
    # Reference, in float64: every BatchNorm's running mean / variance is the equally weighted
    # mean of its per-batch statistics over the last `keep` inputs, in training mode.
    ref = copy.deepcopy(gan.ema).double().train()
    seen: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    hooks = [m.register_forward_hook(lambda mod, args, out, name=name: seen.setdefault(name, []).append(
                 (args[0].mean((0, 2, 3)), args[0].var((0, 2, 3), unbiased=True))))
             for name, m in ref.named_modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for x in inputs[-keep:]:
            ref(x.to(torch.bfloat16).double())
    for h in hooks:
        h.remove()
    g = trainer.inference_generator()   # refreshes (precision fp32 in tiny-test)
    assert g is gan.ema and not g.training
    assert torch.equal(torch.get_rng_state(), rng)
    state = g.state_dict()
    for name, stats in seen.items():
        mean = torch.stack([m for m, _ in stats]).mean(0)
        var = torch.stack([v for _, v in stats]).mean(0)
        torch.testing.assert_close(state[f"{name}.running_mean"].double(), mean, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(state[f"{name}.running_var"].double(), var, atol=1e-4, rtol=1e-3)
    # Weights untouched, momentum restored, nothing to do until the next step.
    assert all(torch.equal(state[k], v) for k, v in ema_weights.items() if "running" not in k and "tracked" not in k)
    assert all(m.momentum == 0.1 for m in g.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert not gan.refresh_ema_statistics()
    # They are not the trained network's.
    live = trainer.generator.state_dict()
    assert any(not torch.allclose(state[k], live[k]) for k in state if k.endswith("running_var"))
    with pytest.raises(InputError, match="ema_bn_batches"):
        tc.load_config(preset_name="tiny-test", overrides=["ema_bn_batches=-1"])


@pytest.mark.parametrize("validate", [True, False])
def test_periodic_checkpoints_keep_the_last_validations_statistics(tmp_path, validate):
    """With validation on, a periodic checkpoint stores the weight average with the statistics of
    the last validation (not re-estimated); without it, and at the final save, they are refreshed."""
    val = {"every": 4 if validate else 0, "datasets": ["des19", "pbr"], "size": 64, "snapshot_items": 0}
    cfg = with_data(tmp_path / "data", steps=6, ema_decay=0.6, ema_bn_batches=2, checkpoint={"every": 2},
                    validation=val)
    trainer = Trainer(cfg, tmp_path / "run")
    seen = {}

    def on_step(report):
        if report.checkpoint:
            stored = load_checkpoint(report.checkpoint)["generator_ema"]
            live = trainer.gan.ema.state_dict()
            assert all(torch.equal(stored[k], v) for k, v in live.items())
            seen[report.step] = trainer.gan._ema_bn_stale

    trainer.run(on_step=on_step)
    # Step 2: before any validation the statistics stay stale; step 4: the validation refreshed them.
    assert seen == ({2: True, 4: False} if validate else {2: False, 4: False})
    final = load_checkpoint(tmp_path / "run" / "last.pt")["generator_ema"]
    assert not trainer.gan._ema_bn_stale
    assert all(torch.equal(final[k], v) for k, v in trainer.gan.ema.state_dict().items())


def test_refreshed_statistics_are_the_mean_weights_own_on_the_runs_last_inputs(tmp_path):
    """``with_refreshed_statistics`` keeps a mean of snapshots' weights and gives it the BatchNorm
    statistics of those weights on the run's last steps' inputs (a float64 reference)."""
    from surfacenet_cli.training.checkpoint import averaged_checkpoint
    from surfacenet_cli.training.networks import build_generator
    from surfacenet_cli.training.trainer import with_refreshed_statistics

    cfg = tiny(steps=6, ema_decay=0.6, ema_bn_batches=2, checkpoint={"every": 100, "weights_every": 3})
    trainer = Trainer(cfg, tmp_path / "run")
    trainer.run()
    snaps = [load_checkpoint(p) for p in sorted((tmp_path / "run" / "weights").glob("step_*.pt"))]
    assert [s["step"] for s in snaps] == [3, 6]
    mean = averaged_checkpoint(snaps)
    out = with_refreshed_statistics(save_checkpoint(mean, tmp_path / "mean.pt"), batches=3)
    assert out["statistics_steps"] == [3, 6] and out["averaged_steps"] == [3, 6] and out["step"] == 6
    stats = [k for k in mean["generator"] if "running" in k]
    assert stats and all(torch.equal(out["generator"][k], v) for k, v in mean["generator"].items()
                         if "running" not in k and "tracked" not in k)
    ref = build_generator(mean["generator_config"])
    ref.load_state_dict(mean["generator"])
    ref = ref.double().train()
    seen: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}
    for name, m in ref.named_modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.register_forward_hook(lambda mod, args, o, name=name: seen.setdefault(name, []).append(
                (args[0].mean((0, 2, 3)), args[0].var((0, 2, 3), unbiased=True))))
    with torch.no_grad():
        for step in (3, 4, 5):
            batch = trainer.data.batch(step, int(cfg["batch_size"]), trainer.real_batch)
            assert batch.real is None  # tiny-test has no real-photo stream
            ref((batch.image * 2 - 1).to(torch.bfloat16).double())
    assert len(seen) == len(stats) // 2
    for name, values in seen.items():
        torch.testing.assert_close(out["generator"][f"{name}.running_mean"].double(),
                                   torch.stack([m for m, _ in values]).mean(0), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out["generator"][f"{name}.running_var"].double(),
                                   torch.stack([v for _, v in values]).mean(0), atol=1e-4, rtol=1e-3)
    assert any(not torch.allclose(out["generator"][k], mean["generator"][k]) for k in stats)
    with pytest.raises(ValueError, match="batches must be >= 1"):
        with_refreshed_statistics(tmp_path / "mean.pt", batches=0)


def test_weight_average_is_checkpointed_resumed_and_exported(tmp_path):
    from surfacenet_cli.training.checkpoint import averaged_checkpoint, inference_weights
    from surfacenet_cli.training.export import generator_from_checkpoint

    cfg = tiny(steps=4, ema_decay=0.9, checkpoint={"every": 100})
    first = Trainer(cfg, tmp_path / "run")
    first.run(stop_at=2)
    saved = load_checkpoint(tmp_path / "run" / "last.pt")
    ema = saved["generator_ema"]
    assert all(torch.equal(ema[k], v) for k, v in first.ema.state_dict().items())
    assert inference_weights(saved) is ema
    resumed = Trainer(cfg, tmp_path / "run", resume=tmp_path / "run" / "last.pt")
    assert all(torch.equal(resumed.ema.state_dict()[k], v) for k, v in ema.items())
    assert saved["ema_updates"] == 2 and resumed.ema_updates == 2
    assert resumed.inference_generator() is resumed.ema
    # Exports, slim copies and averages use the weight average, not the trained weights.
    exported = generator_from_checkpoint(saved).state_dict()
    assert all(torch.equal(exported[k], v.float()) for k, v in ema.items())
    slim = slim_checkpoint(saved)
    assert slim["generator_ema"] is None and all(torch.equal(slim["generator"][k], v) for k, v in ema.items())
    assert all(torch.equal(averaged_checkpoint([saved])["generator"][k], v) for k, v in ema.items())
    # Without an average the trained weights are used, and none is stored.
    plain = Trainer(tiny(steps=1), tmp_path / "plain")
    plain.run()
    state = load_checkpoint(tmp_path / "plain" / "last.pt")
    assert state["generator_ema"] is None and inference_weights(state) is state["generator"]
    with pytest.raises(InputError, match="ema_decay must be in"):
        tc.load_config(preset_name="tiny-test", overrides=["ema_decay=1"])


def test_weight_snapshots_keep_the_newest_averages_of_their_steps(tmp_path):
    """``checkpoint.weights_every`` writes slim snapshots of the weight average at its steps, keeps
    the newest ``weights_keep`` and clears a killed run's temp file; a snapshot taken at the last
    step holds the same inference weights as ``last.pt``."""
    cfg = tiny(steps=6, ema_decay=0.9, checkpoint={"every": 100, "weights_every": 2, "weights_keep": 2})
    folder = tmp_path / "run" / "weights"
    folder.mkdir(parents=True)
    (folder / ".step_0000002.pt.abc.tmp").write_bytes(b"left by a kill")
    Trainer(cfg, tmp_path / "run").run()
    assert sorted(p.name for p in folder.iterdir()) == ["step_0000004.pt", "step_0000006.pt"]
    last = load_checkpoint(tmp_path / "run" / "last.pt")
    snap = load_checkpoint(folder / "step_0000006.pt")
    assert snap["step"] == 6 and snap["optimizers"] is None and snap["generator_ema"] is None
    assert all(torch.equal(snap["generator"][k], v) for k, v in last["generator_ema"].items())
    four = load_checkpoint(folder / "step_0000004.pt")
    assert four["step"] == 4
    assert any(not torch.equal(four["generator"][k], v) for k, v in snap["generator"].items())
    with pytest.raises(InputError, match="checkpoint.weights_keep must be a non-negative integer"):
        tc.load_config(preset_name="tiny-test", overrides=["checkpoint.weights_keep=-1"])


# ------------------------------------------------------------------------------ step profiling


def test_profiled_steps_time_every_part_and_train_the_same(tmp_path):
    from surfacenet_cli.training.step import TIMED_PARTS

    changes = {"steps": 2, "ema_decay": 0.9, "validation": {"every": 0}, "loss": {"rendering_weight": 1.0}}
    cfg = with_data(tmp_path / "data", **changes)
    trainer = Trainer(cfg, tmp_path / "direct")
    batch = trainer.data.batch(0, 2, 2)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    losses = trainer.train_step(batch, timings=timings)
    wall = time.perf_counter() - start
    # Every part runs with adversarial + real photos + rendering loss + weight average on.
    assert set(timings) == set(TIMED_PARTS), timings
    assert all(v >= 0.0 for v in timings.values())
    assert sum(timings.values()) <= wall
    assert {"d", "adv_syn", "adv_real", "render", "total"} <= set(losses)

    reports: dict[str, list] = {"on": [], "off": []}
    for mode in reports:
        run = Trainer(cfg, tmp_path / mode)
        run.run(profile=mode == "on", on_step=reports[mode].append)
    for on, off in zip(reports["on"], reports["off"], strict=True):
        assert off.timings is None
        assert set(on.timings) == {"data", *TIMED_PARTS}
        assert all(v >= 0.0 for v in on.timings.values()) and sum(on.timings.values()) <= on.seconds
        assert on.timings["data"] <= on.seconds
        assert on.losses == off.losses  # profiling changes no result
    a, b = (load_checkpoint(tmp_path / mode / "last.pt") for mode in ("on", "off"))
    assert all(torch.equal(v, b["generator"][k]) for k, v in a["generator"].items())


def test_light_channels_train_validate_export_and_capture(tmp_path):
    """A generator with light channels, started from one without: the stream gives it channels
    (zeros for natural light), validation estimates them from each photo as capture does, the
    light weights move, and the exported file takes 6 channels that capture fills in."""
    from click.testing import CliRunner

    from surfacenet_cli.cli import main
    from surfacenet_cli.contract import parse_contract
    from surfacenet_cli.io import write_map
    from surfacenet_cli.session import load_generator
    from surfacenet_cli.training.networks import build_generator

    torch.manual_seed(8)
    old = build_generator(tiny()["generator"])
    save_checkpoint({"generator": old.state_dict(), "generator_config": old.config, "step": 7}, tmp_path / "old.pt")
    cfg = with_data(tmp_path / "data", steps=3, generator={"light_channels": 3},
                    validation={"every": 3, "datasets": ["des19", "pbr"], "size": 64, "snapshot_items": 2})
    cfg["data"]["scenes"] = {"natural_fraction": 0.5}
    trainer = Trainer(cfg, tmp_path / "run", init_from=tmp_path / "old.pt")
    assert trainer.validation.light.shape == (4, 3, 64, 64)
    batch = trainer.data.batch(0, 2, 0)
    assert batch.light.shape == (2, 3, 64, 64)
    gen = trainer.generator
    trainer.run()
    params = dict(gen.named_parameters())
    for key, (dim, start) in gen.light_inputs.items():
        assert params[key].narrow(dim, start, 3).abs().max() > 0, key
    onnx_path = tmp_path / "light.onnx"
    runner = CliRunner()
    result = runner.invoke(main, ["export", str(tmp_path / "run" / "last.pt"), "-o", str(onnx_path), "-q"])
    assert result.exit_code == 0, result.output
    contract = load_generator(onnx_path).contract
    assert contract.input.channels == 6 and contract.input.light == "flash-offset"
    assert parse_contract(contract.to_json()) == contract
    photo = np.random.default_rng(4).uniform(0.05, 0.9, (72, 88, 3)).astype(np.float32)
    write_map(tmp_path / "photo.png", "diffuse", photo, fmt="png")
    for light in ("auto", "none"):
        result = runner.invoke(main, ["capture", str(tmp_path / "photo.png"), "-o", str(tmp_path / light), "--json",
                                      "--model", str(onnx_path), "--tile", "64", "--overlap", "16", "--threads", "1",
                                      "--flips", "2", "--light", light])
        assert result.exit_code == 0, result.output
        record = json.loads(result.output.strip().splitlines()[-1])
        assert record["status"] == "ok" and "flash" in record


def test_save_long_run_writes_a_resumable_slim_checkpoint_and_only_the_validation_records(tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(tiny(steps=4), run)
    try:
        trainer.run(stop_at=2)
    finally:
        trainer.close()
    # A run's metrics: step lines and validation records (tiny-test validates nothing itself).
    lines = [json.dumps({"step": 1, "sup": 2.0}), json.dumps({"step": 2, "validation": {"flash": {}}}),
             json.dumps({"step": 2, "sup": 1.5})]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    target = tmp_path / "checkpoints" / "long-run.pt"
    target.parent.mkdir()
    env = {**os.environ, "LONG_RUN_CHECKPOINT": str(target), "BIN": str(Path(sys.executable).parent)}
    subprocess.run(["bash", str(REPO / "scripts" / "save_long_run.sh"), str(run)], check=True, env=env,
                   capture_output=True, text=True)
    slim = load_checkpoint(target)
    assert slim["optimizers"] is None and slim["step"] == 2
    records = (tmp_path / "checkpoints" / "long-run.validation.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in records] == [2] and "validation" in json.loads(records[0])
    assert not list(target.parent.glob("*.tmp"))
    resumed = Trainer(tiny(steps=4), tmp_path / "resumed", resume=target)
    try:
        assert resumed.step == 2
    finally:
        resumed.close()
