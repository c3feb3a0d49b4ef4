"""Seconds per SurfaceNet training step on this machine, per generator config, fp32 and bf16.

One step = the paper's GAN step at batch 6, 256² crops: a discriminator update (real maps vs
detached generated maps, standard log loss) and a generator update (L_sup = Σ L1 + β(1 − MS-SSIM)
plus α·L_adv), both with Adam (lr 4e-5). ``--real`` adds the unlabeled-photo stream (a second
batch of photos through the generator and the discriminator, adversarial term only). Inputs are
random tensors: data loading and rendering are not timed. Prints a Markdown table.

On a shared machine, use ``--threads 1`` when other processes keep the cores busy: OpenMP worker
threads that spin-wait for a descheduled sibling make 2-thread steps several times slower than
1-thread steps under oversubscription (measured: 42 s vs 7 s per compact step at load 7 on 2 cores).

    python benchmarks/bench_train.py [--configs compact,resnet50,paper] [--threads 2] [--steps 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from surfacenet_cli.training.losses import adversarial_loss, generator_loss, supervised_loss  # noqa: E402
from surfacenet_cli.training.networks import (  # noqa: E402
    GENERATORS,
    build_discriminator,
    build_generator,
    count_flops,
    count_parameters,
)
from surfacenet_cli.training.step import resolve_precision  # noqa: E402


def train_step(gen, disc, opt_g, opt_d, photo, target, real_photo, *, bf16: bool, alpha: float = 0.2) -> None:
    """One discriminator + one generator update (see module docstring)."""
    objective = adversarial_loss("standard")
    autocast = torch.autocast(photo.device.type, dtype=torch.bfloat16, enabled=bf16)
    with autocast:
        with torch.no_grad():
            fakes = [gen(photo)] + ([gen(real_photo)] if real_photo is not None else [])
        loss_d = sum(objective.discriminator(disc(target), disc(f)) for f in fakes)
    opt_d.zero_grad(set_to_none=True)
    loss_d.backward()
    opt_d.step()
    with autocast:
        pred = gen(photo)
        sup, _ = supervised_loss(pred, target)
        logits = [disc(pred)] + ([disc(gen(real_photo))] if real_photo is not None else [])
        total, _ = generator_loss(sup, logits, alpha=alpha)
    opt_g.zero_grad(set_to_none=True)
    total.backward()
    opt_g.step()


def bench(name: str, *, batch: int, size: int, steps: int, warmup: int, modes: list[str], real: bool,
          disc_config: dict) -> dict:
    torch.manual_seed(0)
    gen = build_generator({"name": name})
    disc = build_discriminator(disc_config)
    row = {
        "config": name,
        "params": count_parameters(gen),
        "gflops": count_flops(gen, torch.zeros(1, 3, size, size)) / 1e9,
        "d_params": count_parameters(disc),
    }
    opt_g = torch.optim.Adam(gen.parameters(), lr=4e-5, betas=(0.5, 0.999))
    opt_d = torch.optim.Adam(disc.parameters(), lr=4e-5, betas=(0.5, 0.999))
    photo = torch.rand(batch, 3, size, size) * 2 - 1
    real_photo = torch.rand(batch, 3, size, size) * 2 - 1 if real else None
    with torch.no_grad():
        target = gen(torch.rand(batch, 3, size, size) * 2 - 1)
    for mode in modes:
        times = []
        for i in range(warmup + steps):  # warm-up steps: allocations, oneDNN kernel choice
            t0 = time.perf_counter()
            train_step(gen, disc, opt_g, opt_d, photo, target, real_photo, bf16=mode == "bf16")
            if i >= warmup:
                times.append(time.perf_counter() - t0)
        row[mode] = statistics.median(times)
        print(f"  {name} {mode}: {row[mode]:.2f} s/step", file=sys.stderr, flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default=",".join(GENERATORS), help="comma-separated generator presets")
    parser.add_argument("--modes", default="fp32,bf16", help="fp32, bf16 and/or auto (this machine's choice)")
    parser.add_argument("--batch", type=int, default=6)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=2, help="timed steps (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--real", action="store_true", help="include the unlabeled real-photo stream")
    parser.add_argument("--disc-base", type=int, default=64, help="patch discriminator base width")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.configs.split(",") if n.strip()]
    unknown = [n for n in names if n not in GENERATORS]
    if unknown:
        parser.error(f"unknown config(s) {', '.join(unknown)}; valid: {', '.join(GENERATORS)}")
    modes = [m.strip() for m in args.modes.split(",")]
    if not set(modes) <= {"fp32", "bf16", "auto"}:
        parser.error("--modes takes fp32, bf16 and/or auto")
    # auto: the precision `surfacenet train` takes on this machine (bf16 only where it is native).
    modes = list(dict.fromkeys(resolve_precision(m, torch.device("cpu")) for m in modes))
    disc_config = {"name": "patch", "base": args.disc_base}
    rows = [bench(n, batch=args.batch, size=args.size, steps=args.steps, warmup=args.warmup, modes=modes,
                  real=args.real, disc_config=disc_config) for n in names]
    stream = "synthetic + real" if args.real else "synthetic"
    print(f"\nTraining step, batch {args.batch}, {args.size}², G + patch D (base {args.disc_base}, "
          f"{rows[0]['d_params'] / 1e6:.2f} M params) + losses, Adam; {stream} stream; "
          f"{args.threads} threads; median of {args.steps} steps after {args.warmup} warm-up.\n")
    header = "| config | params (M) | GFLOPs / 256² fwd | " + " | ".join(f"{m} s/step" for m in modes) + " |"
    print(header)
    print("|" + "---|" * (3 + len(modes)))
    for row in rows:
        times = " | ".join(f"{row[m]:.2f}" for m in modes)
        gflops = row["gflops"] * (256 * 256) / (args.size * args.size)
        print(f"| {row['config']} | {row['params'] / 1e6:.2f} | {gflops:.1f} | {times} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
