"""The ship rule (``surfacenet_cli.training.ship_rule``) and ``scripts/ship_check.py``, on hand-built
``surfacenet eval --json-out`` files."""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

from surfacenet_cli.training.ship_rule import MAP_TOLERANCE, SHIP_RULE, ShipRuleError, ship_decision

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "ship_check.py"

#: 0.2.1's make eval means (docs/training-log.md), and a made-up normal correlation.
BASELINE = {
    "flash": {"diffuse": 0.111, "normal": 0.045, "roughness": 0.164, "specular": 0.043, "rendering": 0.157,
              "normal_corr": 0.020},
    "natural": {"diffuse": 0.090, "normal": 0.045, "roughness": 0.174, "specular": 0.043, "rendering": 0.134,
                "normal_corr": 0.015},
    "phone": {"diffuse": 0.110, "normal": 0.044, "roughness": 0.174, "specular": 0.045, "rendering": 0.155,
              "normal_corr": 0.028},
}


def better_everywhere() -> dict:
    means = copy.deepcopy(BASELINE)
    for lighting in means.values():
        for key in lighting:
            lighting[key] *= 1.2 if key == "normal_corr" else 0.9
    return means


def eval_doc(means: dict, *, seed: int = 0, names=("1_a", "2_b"),
             lightings=("flash", "natural", "phone")) -> dict:
    """What ``surfacenet eval --lighting all --json-out`` writes, with only the numbers that matter
    filled in (per-sample rows carry the same values)."""
    results = []
    for lighting in lightings:
        model = {**means.get(lighting, means["natural"]), "msssim_diffuse": None}
        rows = [{"name": n, "group": "des19", "model": model, "baseline": model} for n in names]
        results.append({"lighting": lighting, "samples": rows, "skipped": [],
                        "summary": {"all": {"n": len(rows), "model": model, "baseline": model, "ratio": {}}}})
    return {"model": "m.onnx", "model_name": "surfacenet-compact", "data": "../shared/data",
            "split": "configs/split.json", "subset": "validation", "seed": seed, "size": 256, "results": results,
            "bars": [], "warnings": []}


def write(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def baseline_file(tmp_path) -> Path:
    return write(tmp_path / "baseline.json", eval_doc(BASELINE))


def decide(tmp_path, baseline_file, means: dict, **kwargs):
    return ship_decision(write(tmp_path / "candidate.json", eval_doc(means, **kwargs)), baseline_file)


def test_the_rule_has_the_eleven_checks_of_issue_29():
    assert SHIP_RULE[:3] == (("flash", "rendering", "lower"), ("natural", "rendering", "lower"),
                             ("flash", "normal_corr", "higher"))
    assert sorted(SHIP_RULE[3:]) == sorted((light, m, "within") for light in ("flash", "natural")
                                           for m in ("diffuse", "normal", "roughness", "specular"))
    assert MAP_TOLERANCE == 1.05


def test_a_candidate_better_everywhere_ships(tmp_path, baseline_file):
    decision = decide(tmp_path, baseline_file, better_everywhere())
    assert decision.ship and decision.failed == ()
    assert len(decision.checks) == 12  # the 11 of the rule, and whole phone photos' rendering
    rough = next(c for c in decision.checks if (c.lighting, c.metric) == ("natural", "roughness"))
    assert (rough.candidate, rough.baseline) == (pytest.approx(0.174 * 0.9), 0.174)
    assert rough.ratio == pytest.approx(0.9) and rough.passed
    corr = next(c for c in decision.checks if c.metric == "normal_corr")
    assert corr.lighting == "flash" and corr.ratio == pytest.approx(1.2)
    table = decision.format_table()
    assert "SHIP: every check passed" in table and "FAIL" not in table
    row = next(line for line in table.splitlines() if line.startswith("  natural roughness"))
    assert row.split() == ["natural", "roughness", "RMSE", "0.1566", "0.1740", "0.900", "<=", "1.05x", "baseline", "pass"]
    assert "  flash normal correlation" in table


@pytest.mark.parametrize("lighting", ["flash", "natural"])
def test_a_map_6_percent_worse_fails_naming_it_and_4_percent_passes(tmp_path, baseline_file, lighting):
    means = better_everywhere()
    means[lighting]["roughness"] = BASELINE[lighting]["roughness"] * 1.06
    decision = decide(tmp_path, baseline_file, means)
    assert not decision.ship
    assert [c.label for c in decision.failed] == [f"{lighting} roughness RMSE"]
    assert decision.failed[0].ratio == pytest.approx(1.06)
    assert decision.format_table().splitlines()[-1] == f"DO NOT SHIP: 1 check(s) failed: {lighting} roughness RMSE"

    means[lighting]["roughness"] = BASELINE[lighting]["roughness"] * 1.04
    assert decide(tmp_path, baseline_file, means).ship
    means[lighting]["roughness"] = BASELINE[lighting]["roughness"] * MAP_TOLERANCE  # the limit itself passes
    assert decide(tmp_path, baseline_file, means).ship


@pytest.mark.parametrize("lighting, metric", [("flash", "rendering"), ("natural", "rendering"),
                                              ("flash", "normal_corr")])
def test_equal_is_not_better_for_the_renderings_and_the_normal_correlation(tmp_path, baseline_file, lighting,
                                                                           metric):
    means = better_everywhere()
    means[lighting][metric] = BASELINE[lighting][metric]
    decision = decide(tmp_path, baseline_file, means)
    assert [(c.lighting, c.metric) for c in decision.failed] == [(lighting, metric)]
    # Worse fails too, and a rendering a little better passes however small the margin.
    means[lighting][metric] = BASELINE[lighting][metric] * (0.99 if metric == "normal_corr" else 1.01)
    assert not decide(tmp_path, baseline_file, means).ship
    means[lighting][metric] = BASELINE[lighting][metric] * (1.0001 if metric == "normal_corr" else 0.9999)
    assert decide(tmp_path, baseline_file, means).ship


def test_natural_light_s_normal_correlation_plays_no_part(tmp_path, baseline_file):
    means = better_everywhere()
    means["natural"]["normal_corr"] = -1.0
    assert decide(tmp_path, baseline_file, means).ship


def test_a_baseline_correlation_of_zero_or_less_has_no_ratio(tmp_path):
    base = copy.deepcopy(BASELINE)
    base["flash"]["normal_corr"] = -0.01
    decision = ship_decision(write(tmp_path / "c.json", eval_doc(better_everywhere())),
                             write(tmp_path / "b.json", eval_doc(base)))
    corr = next(c for c in decision.checks if c.metric == "normal_corr")
    assert math.isnan(corr.ratio) and corr.passed
    assert any(line.startswith("  flash normal correlation") and " - " in line
               for line in decision.format_table().splitlines())


def test_missing_keys_name_the_file_and_the_key(tmp_path, baseline_file):
    doc = eval_doc(better_everywhere())
    del doc["results"][1]["summary"]["all"]["model"]["roughness"]
    path = write(tmp_path / "candidate.json", doc)
    with pytest.raises(ShipRuleError) as info:
        ship_decision(path, baseline_file)
    assert str(path) in str(info.value)
    assert "results[lighting=natural].summary.all.model.roughness" in str(info.value)

    doc = eval_doc(BASELINE)
    del doc["results"][0]["summary"]["all"]
    path = write(tmp_path / "baseline2.json", doc)
    with pytest.raises(ShipRuleError, match=r"baseline2\.json: no key results\[lighting=flash\]\.summary\.all\.model"):
        ship_decision(baseline_file, path)

    doc = eval_doc(BASELINE)
    doc["results"] = doc["results"][:1]  # evaluated with --lighting flash
    with pytest.raises(ShipRuleError, match=r"flash\.json: no result with lighting 'natural'"):
        ship_decision(write(tmp_path / "flash.json", doc), baseline_file)

    doc = eval_doc(BASELINE)
    doc["results"][0]["summary"]["all"]["model"]["rendering"] = None  # how eval writes NaN
    with pytest.raises(ShipRuleError, match=r"null\.json: results\[lighting=flash\]\.summary\.all\.model\.rendering "
                                            r"is None, not a finite number"):
        ship_decision(write(tmp_path / "null.json", doc), baseline_file)


def test_unreadable_files_are_named(tmp_path, baseline_file):
    with pytest.raises(ShipRuleError, match=r"nothing\.json: cannot read"):
        ship_decision(tmp_path / "nothing.json", baseline_file)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ShipRuleError, match=r"bad\.json: not JSON"):
        ship_decision(baseline_file, tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("[1]")
    with pytest.raises(ShipRuleError, match=r"other\.json: no 'results' list"):
        ship_decision(tmp_path / "other.json", baseline_file)


def test_files_measured_differently_are_refused(tmp_path, baseline_file):
    with pytest.raises(ShipRuleError, match="not measured the same way: the seed differs"):
        decide(tmp_path, baseline_file, better_everywhere(), seed=1)
    with pytest.raises(ShipRuleError, match=r"the flash materials differ \(in one only: 2_b, 3_c\)"):
        decide(tmp_path, baseline_file, better_everywhere(), names=("1_a", "3_c"))


def load_script():
    spec = importlib.util.spec_from_file_location("ship_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_script_prints_the_table_and_exits_0_to_ship_1_not(tmp_path, baseline_file, capsys):
    script = load_script()
    good = write(tmp_path / "good.json", eval_doc(better_everywhere()))
    assert script.main([str(good), str(baseline_file)]) == 0
    out = capsys.readouterr().out
    assert sum(line.endswith(" pass") for line in out.splitlines()) == 12 and "SHIP: every check passed" in out

    means = better_everywhere()
    means["natural"]["specular"] = 0.05
    bad = write(tmp_path / "bad.json", eval_doc(means))
    assert script.main([str(bad), str(baseline_file)]) == 1
    assert "DO NOT SHIP: 1 check(s) failed: natural specular RMSE" in capsys.readouterr().out

    assert script.main([str(tmp_path / "missing.json"), str(baseline_file)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing.json" in err and len(err.splitlines()) == 1


def test_the_script_runs_without_torch(tmp_path, baseline_file):
    import subprocess

    code = ("import runpy, sys\n"
            "script = sys.argv.pop(1)\n"
            "try:\n    runpy.run_path(script, run_name='__main__')\n"
            "finally:\n    print('torch imported:', 'torch' in sys.modules, file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", code, str(SCRIPT), str(baseline_file), str(baseline_file)],
                            capture_output=True, text=True, check=False)
    assert result.stderr.splitlines()[-1] == "torch imported: False", result.stderr
    assert result.returncode == 1  # equal renderings and correlation do not ship
    assert "DO NOT SHIP: 4 check(s) failed" in result.stdout  # the three renderings, the correlation


def test_whole_phone_photos_rendered_worse_fail_where_both_files_have_them(tmp_path, baseline_file):
    means = better_everywhere()
    means["phone"]["rendering"] = BASELINE["phone"]["rendering"] * 1.03  # session 18's pool-branch: 0.160 vs 0.155
    decision = decide(tmp_path, baseline_file, means)
    assert not decision.ship
    assert [c.label for c in decision.failed] == ["phone rendering RMSE"]
    # The phone photos' maps play no part: only what the user sees of them.
    means = better_everywhere()
    means["phone"]["diffuse"] *= 2.0
    assert decide(tmp_path, baseline_file, means).ship


def test_without_phone_photos_in_both_files_that_check_is_said_to_be_left_out(tmp_path):
    baseline = write(tmp_path / "baseline.json", eval_doc(BASELINE, lightings=("flash", "natural")))
    candidate = write(tmp_path / "candidate.json", eval_doc(better_everywhere()))
    decision = ship_decision(candidate, baseline)
    assert decision.ship and decision.not_measured == ("phone rendering RMSE",)
    assert "phone rendering RMSE: not checked" in decision.format_table()
    assert all(c.lighting != "phone" for c in decision.checks)
