"""The crop-size curriculum, the adversarial cadence and channels-last networks in the loop."""

from __future__ import annotations

import json
import math
from collections import Counter

import pytest
import torch
from click.testing import CliRunner

from surfacenet_cli.errors import InputError
from surfacenet_cli.training import config as tc
from surfacenet_cli.training.checkpoint import load_checkpoint
from surfacenet_cli.training.curriculum import crop_at, expected_pixels, largest_crop, parse_crop_schedule
from surfacenet_cli.training.trainer import Trainer

SCHEDULE = [
    {"until": 0.5, "sizes": [64, 80], "weights": [3, 1]},
    {"until": 1.0, "sizes": [96]},
]


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(**changes) -> dict:
    return tc.validate(tc.merge(tc.preset("tiny-test"), changes))


def test_crop_draws_follow_the_phase_weights_and_are_a_function_of_the_step():
    phases = parse_crop_schedule(SCHEDULE, 96)
    total = 4000
    first = [crop_at(phases, s, total, seed=7, default=96) for s in range(total // 2)]
    counts = Counter(first)
    assert set(counts) == {64, 80}
    # 2,000 draws at p = 3/4: the count of 64 is within 5 standard deviations of 1,500.
    assert abs(counts[64] - 1500) < 5 * math.sqrt(2000 * 0.75 * 0.25), counts
    assert {crop_at(phases, s, total, seed=7, default=96) for s in range(total // 2, total)} == {96}
    assert first == [crop_at(phases, s, total, seed=7, default=96) for s in range(total // 2)]
    assert first != [crop_at(phases, s, total, seed=8, default=96) for s in range(total // 2)]
    assert crop_at((), 5, total, seed=7, default=80) == 80
    # Mean pixels: half the run at (3·64² + 80²)/4, half at 96².
    assert expected_pixels(phases, 96) == pytest.approx(0.5 * (3 * 64**2 + 80**2) / 4 + 0.5 * 96**2)
    assert expected_pixels((), 64) == 64**2


@pytest.mark.parametrize("spec, message", [
    ([{"until": 1.0, "sizes": [68]}], "multiples of 8"),
    ([{"until": 1.0, "sizes": [56]}], r"in \[64, crop_size=64\]"),
    ([{"until": 1.0, "sizes": [128]}], "crop_size=64"),
    ([{"until": 0.5, "sizes": [64]}], "cover the whole run"),
    ([{"until": 0.6, "sizes": [64]}, {"until": 0.4, "sizes": [64]}], "increasing"),
    ([{"until": 1.0, "sizes": [64, 64], "weights": [1]}], "2 positive numbers"),
    ([{"until": 1.0, "size": [64]}], "until, sizes"),
    ("32", "must be a list"),
])
def test_bad_crop_schedules_are_rejected_with_the_reason(spec, message):
    with pytest.raises(InputError, match=message):
        parse_crop_schedule(spec, 64)
    with pytest.raises(InputError, match=message):
        tiny(crop_schedule=spec)


def test_batches_and_log_lines_have_the_step_s_crop(tmp_path):
    cfg = tiny(steps=8, crop_size=96, crop_schedule=SCHEDULE, log_every=1)
    trainer = Trainer(cfg, tmp_path / "run")
    for step in range(8):
        side = trainer.data.crop_at(step)
        batch = trainer.data.batch(step, 2, 0)
        assert batch.svbrdf.shape[-2:] == (side, side) and batch.image.shape[-2:] == (side, side)
    trainer.run()
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["crop"] for r in lines] == [trainer.data.crop_at(s) for s in range(8)]
    assert {r["crop"] for r in lines[4:]} == {96} and set(r["batch"] for r in lines) == {2}


def test_adversarial_cadence_updates_d_on_its_steps_with_alpha_times_k(tmp_path):
    cfg = tiny(steps=9, loss={"adversarial_start": 1, "adversarial_every": 3, "alpha": 0.5})
    trainer = Trainer(cfg, tmp_path / "run")
    active = [trainer.gan.adversarial_active(s) for s in range(9)]
    assert active == [False, True, False, False, True, False, False, True, False]
    for step in range(9):
        before = [p.detach().clone() for p in trainer.discriminator.parameters()]
        trainer.step = step
        losses = trainer.train_step(trainer.data.batch(step, 2, 0))
        changed = any(not torch.equal(b, p) for b, p in zip(before, trainer.discriminator.parameters(), strict=True))
        assert changed == active[step]
        if active[step]:
            assert losses["total"] == pytest.approx(losses["sup"] + 0.5 * 3 * losses["adv"], rel=1e-5)
        else:
            assert "d" not in losses and losses["total"] == losses["sup"]
    with pytest.raises(InputError, match="adversarial_every"):
        tiny(loss={"adversarial_every": 0})


def test_channels_last_networks_compute_what_contiguous_ones_do(tmp_path):
    runs = []
    for flag in (False, True):
        trainer = Trainer(tiny(steps=3, channels_last=flag), tmp_path / f"run{flag}")
        convs = [p for p in trainer.generator.parameters() if p.dim() == 4 and p.shape[-1] > 1]
        assert convs and all(p.is_contiguous(memory_format=torch.channels_last) == flag for p in convs)
        batch = trainer.data.batch(0, 2, 0)
        trainer.generator.train()
        pred = trainer.forward(batch)["pred"].detach().clone()
        losses = trainer.train_step(batch)
        grads = [p.grad.detach().clone() for p in trainer.generator.parameters()]
        runs.append((pred, losses, grads))
    (pred0, losses0, grads0), (pred1, losses1, grads1) = runs
    torch.testing.assert_close(pred1, pred0, rtol=1e-4, atol=1e-4)  # fp32 summation order
    assert losses1 == pytest.approx(losses0, rel=1e-4)
    for g0, g1 in zip(grads0, grads1, strict=True):
        # Summation order differs between the layouts (and between CPUs' kernels): elements near
        # zero get an absolute tolerance scaled to the tensor's gradients.
        torch.testing.assert_close(g1.contiguous(), g0, rtol=1e-3, atol=max(1e-5, 1e-3 * float(g0.abs().max())))


def test_gpu_preset_is_the_cpu_recipe_on_cuda_and_its_checkpoints_resume_on_the_cpu(tmp_path):
    cpu, gpu = tc.preset("compact-cpu"), tc.preset("compact-gpu")
    assert gpu["device"] == "cuda" and gpu["data"]["num_workers"] > 1
    differ = {k for k in cpu if cpu[k] != gpu[k]}
    assert differ == {"name", "device", "num_threads", "data", "validation", "checkpoint"}
    assert {k for k in cpu["data"] if cpu["data"][k] != gpu["data"][k]} == {"num_workers"}

    from surfacenet_cli.cli import main

    # The GPU command (the preset, rendering on the training device) on the CPU, shrunk to seconds
    # with overrides; then its checkpoint continues on the CPU as the docs say.
    tiny_net = json.dumps(tc.preset("tiny-test")["generator"])
    shrink = ["--set", f"generator={tiny_net}", "--set", "discriminator.base=8", "--set", "data.split_file=null",
              "--set", 'data.sources=[{"type": "procedural", "pool_size": 2, "resolution": 64}]',
              "--set", "data.real_photos=[]", "--set", "validation.every=0", "--set", "crop_size=80",
              "--set", 'crop_schedule=[{"until": 1.0, "sizes": [64, 80]}]', "--set", "data.num_workers=0",
              "--set", "loss.adversarial_start=0"]
    out = tmp_path / "gpu"
    runner = CliRunner()
    result = runner.invoke(main, ["train", "--preset", "compact-gpu", "--device", "cpu", "--stop-after", "2",
                                  "--out", str(out), "-q", *shrink])
    assert result.exit_code == 0, result.output
    state = load_checkpoint(out / "last.pt")
    assert state["step"] == 2 and state["config"]["name"] == "compact-gpu"
    result = runner.invoke(main, ["train", "--resume", str(out / "last.pt"), "--device", "cpu", "--threads", "1",
                                  "--set", "data.num_workers=0", "--stop-after", "2", "-q"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(out / "last.pt")["step"] == 4


def test_largest_crop_bounds_every_side_drawn_so_far_and_is_reached():
    phases = parse_crop_schedule([{"until": 0.5, "sizes": [64, 96]}, {"until": 1.0, "sizes": [128]}], 128)
    drawn = [crop_at(phases, s, 20, seed=4, default=128) for s in range(20)]
    for n in range(1, 21):
        bound = largest_crop(phases, n, 20, default=128)
        assert max(drawn[:n]) <= bound
        assert bound == (96 if n <= 10 else 128)  # step 10 (t = 0.5) is the second phase's first
    assert largest_crop((), 7, 20, default=160) == 160


def test_the_default_preset_trains_on_two_crop_sizes_in_every_phase_up_to_its_crop_size():
    # Issue 12: varying crop sizes, so that capture can be advised tiles larger than most crops.
    preset = tc.preset("compact-cpu")
    phases = parse_crop_schedule(preset["crop_schedule"], preset["crop_size"])
    total = preset["steps"]
    steps = range(0, total, 7)
    drawn = [(s, crop_at(phases, s, total, seed=preset["seed"], default=preset["crop_size"])) for s in steps]
    bounds = [0.0] + [spec["until"] for spec in preset["crop_schedule"]]
    for spec, start, end in zip(preset["crop_schedule"], bounds[:-1], bounds[1:], strict=True):
        in_phase = Counter(c for s, c in drawn if start * total <= s < end * total)
        assert set(in_phase) == set(spec["sizes"]) and len(in_phase) == 2
        # Equal weights: each size within 5 standard deviations of half the phase's draws.
        n = sum(in_phase.values())
        assert all(abs(count - n / 2) < 5 * math.sqrt(n / 4) for count in in_phase.values()), in_phase
    assert max(c for _, c in drawn) == preset["crop_size"]
