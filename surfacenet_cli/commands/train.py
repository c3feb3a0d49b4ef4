"""``surfacenet train``: train a generator from a config file or a named preset.

Exit codes: 0 when the run reached its last step (or ``--stop-after``); 130 after Ctrl-C
(SIGINT) and 143 after SIGTERM, in both cases once ``last.pt`` is written, so that ``--resume``
continues exactly where the run stopped; 1 for a bad config, data or checkpoint (one line on
stderr). A second Ctrl-C aborts at once without writing a checkpoint.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import click

from ..errors import SurfaceNetError

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning. On a shared machine
# with more busy threads than cores, spinning threads slowed a 2-thread training step 4x.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__all__ = ["train"]

_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _presets() -> list[str]:
    from ..training.config import PRESETS

    return sorted(PRESETS)


@click.command("train")
@click.option("-c", "--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="JSON config file (may name a base preset with a top-level \"preset\" key).")
@click.option("-p", "--preset", "preset_name", type=click.Choice(_presets()), default=None,
              help="Named preset (configs/<name>.json shows each one resolved). Default: compact-cpu.")
@click.option("-o", "--out", "run_dir", type=click.Path(file_okay=False), default=None,
              help="Run folder for last.pt, best.pt, metrics.jsonl and snapshots [default: runs/<name>].")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Total steps (the schedule's length).")
@click.option("--stop-after", type=click.IntRange(min=1), default=None,
              help="Do at most this many steps in this invocation, then checkpoint and exit 0.")
@click.option("--device", default=None, help="cpu, cuda, cuda:N or auto [default: from the config].")
@click.option("--precision", type=click.Choice(["auto", "bf16", "fp32"]), default=None,
              help="bf16 autocast, fp32, or auto: bf16 where the device computes it in hardware "
                   "(CUDA, AMX or AVX-512 BF16 CPUs) [default: from the config].")
@click.option("--resume", "resume", is_flag=False, flag_value="", default=None, metavar="[CKPT]",
              help="Continue a run from CKPT (default: RUN_DIR/last.pt); model, data and seed come from it.")
@click.option("--init-from", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Start from the generator weights of this checkpoint (nothing else is taken).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Master seed.")
@click.option("--data-root", type=click.Path(file_okay=False), default=None,
              help="Folder that data paths in the config are relative to [default: ../shared/data].")
@click.option("--threads", type=click.IntRange(min=0), default=None, help="torch CPU threads (0 = default).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config key (dotted, JSON value), e.g. --set loss.alpha=0.1 (repeatable).")
@click.option("--print-config", is_flag=True, help="Print the resolved config as JSON and exit.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or progress lines.")
def train(config_file: str | None, preset_name: str | None, run_dir: str | None, steps: int | None,
          stop_after: int | None, device: str | None, precision: str | None, resume: str | None,
          init_from: str | None, seed: int | None, data_root: str | None, threads: int | None,
          overrides: tuple[str, ...], print_config: bool, quiet: bool) -> None:
    """Train a SurfaceNet generator (GAN with L_sup + alpha * L_adv, real photos in the loop).

    Works under torchrun for several GPUs or machines (rank 0 writes checkpoints and logs).
    """
    from ..training.config import DEFAULTS, apply_overrides, load_config, merge, validate

    extra = list(overrides)
    for key, value in (("steps", steps), ("seed", seed), ("precision", precision), ("num_threads", threads)):
        if value is not None:
            extra.append(f"{key}={json.dumps(value)}")
    if data_root is not None:
        extra.append(f"data.root={json.dumps(data_root)}")
    checkpoint = None
    try:
        if resume is not None and config_file is None and preset_name is None:
            # Continue as the run began: its own config, changed only where asked.
            checkpoint = _checkpoint_path(resume, run_dir)
            from ..training.checkpoint import load_checkpoint

            saved = load_checkpoint(checkpoint)
            # Over the defaults, so that keys added since the checkpoint was written take theirs.
            config = validate(apply_overrides(merge(DEFAULTS, saved["config"]), extra))
        else:
            if config_file is None and preset_name is None:
                preset_name = "compact-cpu"
            config = load_config(config_file, preset_name=preset_name, overrides=extra)
            if resume is not None:
                checkpoint = _checkpoint_path(resume, run_dir or str(Path("runs") / str(config["name"])))
    except SurfaceNetError as exc:
        raise click.ClickException(str(exc)) from None
    if print_config:
        click.echo(json.dumps(config, indent=1, sort_keys=True))
        return
    if run_dir is not None:
        out = Path(run_dir)
    elif checkpoint is not None:
        out = checkpoint.parent
    else:
        out = Path("runs") / str(config["name"])
    _run(config, out, checkpoint, init_from, device, stop_after, quiet)


def _checkpoint_path(resume: str, run_dir: str | None) -> Path:
    if resume:
        path = Path(resume)
    elif run_dir is not None:
        path = Path(run_dir) / "last.pt"
    else:
        raise click.ClickException("--resume without a checkpoint path needs --out RUN_DIR (or a config/preset)")
    if not path.is_file():
        raise click.ClickException(f"{path}: no checkpoint to resume from")
    return path


def _run(config: dict, out: Path, checkpoint: Path | None, init_from: str | None, device: str | None,
         stop_after: int | None, quiet: bool) -> None:
    from tqdm import tqdm

    from ..training.trainer import Trainer

    try:
        trainer = Trainer(config, out, resume=checkpoint, init_from=init_from, device=device)
    except SurfaceNetError as exc:
        raise click.ClickException(str(exc)) from None
    received: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        if received:  # second signal: give up at once
            raise KeyboardInterrupt
        received.append(signum)
        trainer.request_stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in _EXIT}
    main = trainer.dist.is_main
    if main and not quiet:
        how = " (auto: bf16 where the device computes it in hardware)" if config["precision"] == "auto" else ""
        click.echo(f"training on {trainer.device}, precision {trainer.precision}{how}", err=True)
    total = int(trainer.config["steps"])
    end = total if stop_after is None else min(total, trainer.step + stop_after)
    bar = tqdm(total=end, initial=trainer.step, unit="step", file=sys.stderr, dynamic_ncols=True,
               disable=quiet or not main or not sys.stderr.isatty())
    lines = not quiet and main and bar.disable
    log_every = max(1, int(trainer.config["log_every"]))

    def on_step(report) -> None:
        shown = {k: report.losses[k] for k in ("sup", "adv", "d") if k in report.losses}
        bar.set_postfix({**{k: f"{v:.3f}" for k, v in shown.items()}, "lr": f"{report.lr:.1e}"}, refresh=False)
        bar.update(1)
        if lines and (report.step % log_every == 0 or report.validation is not None):
            text = " ".join(f"{k}={v:.4f}" for k, v in shown.items())
            click.echo(f"step {report.step}/{report.total_steps} {text} lr={report.lr:.2e} "
                       f"{report.seconds:.2f}s/step", err=True)
        if report.validation is not None:
            parts = []
            for lighting, table in report.validation.items():
                if isinstance(table, dict) and "all" in table:
                    val = table["all"]
                    keys = ("diffuse", "normal", "roughness", "specular", "rendering")
                    parts.append(f"{lighting}: " + " ".join(f"{k}={val[k]:.4f}" for k in keys if k in val))
            message = f"validation @ {report.step}: " + "; ".join(parts)
            bar.write(message, file=sys.stderr) if not bar.disable else (lines and click.echo(message, err=True))

    try:
        result = trainer.run(stop_at=end, on_step=on_step)
    except SurfaceNetError as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        trainer.close()
    if main and not quiet:
        state = "stopped" if result.interrupted else "done"
        click.echo(f"{state} at step {result.step}; checkpoint {result.checkpoint}", err=True)
    if result.interrupted:
        sys.exit(_EXIT.get(received[0], 130) if received else 130)
