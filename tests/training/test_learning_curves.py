"""scripts/learning_curves.py: validation points against samples seen, table and PNG."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "learning_curves.py"


def load_script():
    spec = importlib.util.spec_from_file_location("learning_curves", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_run(folder: Path, first_step: int, batch: int, log_every: int = 1, tiled_from: int | None = None) -> None:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"batch_size": batch, "log_every": log_every}))
    lines = []
    for step in range(first_step, first_step + 6 * log_every, log_every):
        record = {"step": step, "seconds": 0.5}
        if step % 3 == 0:
            record["validation"] = {light: {"all": {"normal_corr": step / 100, "rendering": 1 / step},
                                            "pbr": {"normal_corr": -step / 100, "rendering": 2 / step}}
                                    for light in ("flash", "natural")}
            if tiled_from is not None and step >= tiled_from:
                record["validation"]["tile"] = [128, 32]
        lines.append(json.dumps(record))
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def test_curves_count_samples_from_the_run_s_first_step_and_plot(tmp_path, capsys):
    script = load_script()
    write_run(tmp_path / "a", first_step=1, batch=6)      # a run from scratch
    write_run(tmp_path / "b", first_step=4601, batch=4)   # a run continued from step 4,600
    points = script.read_curve(tmp_path / "b")
    assert [p["step"] for p in points] == [4602, 4605]
    assert [p["samples"] for p in points] == [2 * 4, 5 * 4]
    assert points[0]["flash"]["normal_corr"] == pytest.approx(46.02)
    assert points[1]["seconds"] == pytest.approx(5 * 0.5)
    out = tmp_path / "curves.png"
    assert script.main([str(tmp_path / "a"), str(tmp_path / "b"), "--labels", "A,B", "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = capsys.readouterr().out
    assert "| A | 18 | 3 |" in table and "| B | 20 | 4605 |" in table
    assert script.main([str(tmp_path / "missing")]) == 1
    # A branch drawn from its parent's point: its samples shifted by the offset.
    assert script.main([str(tmp_path / "a"), str(tmp_path / "b"), "--offsets", "0,1000"]) == 0
    assert "| b | 1,008 | 4602 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "a"), "--offsets", "1,2"])
    # Logged every 10 steps from step 10: the run started at step 0.
    write_run(tmp_path / "c", first_step=10, batch=6, log_every=10)
    assert [p["samples"] for p in script.read_curve(tmp_path / "c")] == [30 * 6, 60 * 6]


def test_curves_of_one_validation_group(tmp_path, capsys):
    script = load_script()
    write_run(tmp_path / "a", first_step=1, batch=6)
    points = script.read_curve(tmp_path / "a", "pbr")
    assert [p["flash"]["normal_corr"] for p in points] == pytest.approx([-0.03, -0.06])
    assert script.read_curve(tmp_path / "a", "des19") == [
        {"samples": s, "step": t, "seconds": pytest.approx(x), "tile": "whole"} for s, t, x in ((18, 3, 1.5), (36, 6, 3.0))]
    assert script.main([str(tmp_path / "a"), "--group", "pbr"]) == 0
    assert "| a | 18 | 3 | -0.0300 | 0.6667 |" in capsys.readouterr().out


def test_curves_keep_tiled_and_whole_image_validations_apart(tmp_path, capsys):
    script = load_script()
    write_run(tmp_path / "a", first_step=1, batch=6, tiled_from=5)
    assert [p["tile"] for p in script.read_curve(tmp_path / "a")] == ["whole", "128/32"]
    out = tmp_path / "curves.png"
    assert script.main([str(tmp_path / "a"), "-o", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| a | 18 | 3 |" in table and table.splitlines()[2].endswith("| whole |")
    assert table.splitlines()[3].startswith("| a | 36 | 6 |") and table.splitlines()[3].endswith("| 128/32 |")
