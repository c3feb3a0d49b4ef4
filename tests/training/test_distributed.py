"""Two-process DistributedDataParallel training on CPU (gloo): both ranks end with the same weights,
draw different data, and only rank 0 writes checkpoints and logs."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
import torch.multiprocessing as mp

from surfacenet_cli.training import config as tc

STEPS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, cfg: dict, run_dir: str, dump: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from surfacenet_cli.training.distributed import unwrap
    from surfacenet_cli.training.trainer import Trainer

    trainer = Trainer(cfg, run_dir)
    first = trainer.data.batch(0, 2, 2)
    result = trainer.run()
    torch.save({
        "generator": unwrap(trainer.generator).state_dict(),
        "discriminator": unwrap(trainer.discriminator).state_dict(),
        "names": first.names,
        "image": first.image,
        "step": result.step,
        "world": trainer.dist.world_size,
    }, Path(dump) / f"rank{rank}.pt")
    trainer.close()


def _photos(folder: Path) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(2):
        codes = (rng.uniform(0, 1, (64, 80, 3)) * 255).astype(np.uint8)
        out = oiio.ImageOutput.create(str(folder / f"p{i}.png"))
        assert out.open(str(folder / f"p{i}.png"), oiio.ImageSpec(80, 64, 3, "uint8")) and out.write_image(codes)
        out.close()


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="torch built without gloo")
def test_two_process_ddp_ends_with_identical_weights(tmp_path):
    _photos(tmp_path / "real")
    cfg = tc.merge(tc.preset("tiny-test"), {
        "steps": STEPS,
        "data": {"root": str(tmp_path), "real_photos": [{"path": "real"}]},
        "checkpoint": {"every": 1},
    })
    run_dir, dump = tmp_path / "run", tmp_path / "dump"
    dump.mkdir()
    mp.spawn(_worker, args=(2, _free_port(), cfg, str(run_dir), str(dump)), nprocs=2, join=True)
    r0, r1 = (torch.load(dump / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2 and r0["step"] == r1["step"] == STEPS
    for part in ("generator", "discriminator"):
        assert r0[part].keys() == r1[part].keys()
        for key in r0[part]:
            assert torch.equal(r0[part][key], r1[part][key]), f"{part}.{key} differs between ranks"
    # Rank-aware seeds: the ranks trained on different materials and photos.
    assert r0["names"] != r1["names"] and not torch.equal(r0["image"], r1["image"])
    # Only rank 0 logs: one line per step, and its checkpoint holds the common weights.
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, STEPS + 1))
    state = torch.load(run_dir / "last.pt", weights_only=False)
    for key, value in state["generator"].items():
        assert torch.equal(value, r0["generator"][key])
    # The weights moved away from the common initialisation (the steps did train).
    from surfacenet_cli.training.networks import build_generator
    from surfacenet_cli.training.seeding import derive_seed

    torch.manual_seed(derive_seed(cfg["seed"], "init"))  # the trainer's initialisation
    init = build_generator(cfg["generator"]).state_dict()
    assert any(not torch.equal(init[k], r0["generator"][k]) for k in init if init[k].is_floating_point())
