"""The ship rule: does a candidate model's ``surfacenet eval`` beat the shipped baseline's?

A candidate ships when, on the overall means (``summary["all"]``: every validation material,
the aggregation of the README's table) of two ``surfacenet eval --json-out`` files measured
the same way (same split, subset, seed, size and materials):

==============================  =====================================================
check                           passes when
==============================  =====================================================
flash rendering RMSE            candidate < baseline
natural rendering RMSE          candidate < baseline
flash normal correlation        candidate > baseline
each map RMSE (diffuse, normal, candidate ≤ 1.05 × baseline (no map more than 5 %
roughness, specular), under     worse)
flash and under natural light
==============================  =====================================================

and, where both files have the whole phone photos (``--lighting all``, as ``make eval`` runs it):

==============================  =====================================================
phone rendering RMSE            candidate < baseline
==============================  =====================================================

The crops' flash and natural numbers alone once passed a model that rendered whole phone photos,
the nearest the validation comes to what users shoot, worse than the shipped one
(docs/training-log.md, session 18): where they were measured, those must not get worse either.

The renderings and the normal correlation are what a user sees (the material relit, the relief);
the maps may trade a little against each other. The normal correlation is flash's, as in the
quality bars (:data:`~surfacenet_cli.training.evaluation.QUALITY_BARS`) and the training
run's in-loop validation (``validation.flash.all.normal_corr``).

Pure and torch-free: it reads JSON and returns a :class:`Decision`; ``scripts/ship_check.py``
prints it and sets the exit status.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..conventions import MAP_NAMES
from ..errors import SurfaceNetError

__all__ = [
    "MAP_TOLERANCE",
    "SHIP_RULE",
    "WHERE_MEASURED",
    "ShipRuleError",
    "Check",
    "Decision",
    "read_eval_means",
    "ship_decision",
]

#: A map RMSE may be at most this factor of the baseline's.
MAP_TOLERANCE = 1.05

#: ``(lighting, metric, kind)``: ``lower`` candidate < baseline; ``higher`` candidate > baseline;
#: ``within`` candidate ≤ :data:`MAP_TOLERANCE` × baseline. Metrics are the keys of
#: ``surfacenet eval``'s ``summary`` (RMSE per map, ``rendering``, ``normal_corr``).
SHIP_RULE: tuple[tuple[str, str, str], ...] = (
    ("flash", "rendering", "lower"),
    ("natural", "rendering", "lower"),
    ("flash", "normal_corr", "higher"),
    *((lighting, name, "within") for lighting in ("flash", "natural") for name in MAP_NAMES),
)

#: Checks made where both eval files have the lighting (``surfacenet eval --lighting all``).
WHERE_MEASURED: tuple[tuple[str, str, str], ...] = (("phone", "rendering", "lower"),)

#: The fields of an eval file that must agree between candidate and baseline.
_PROTOCOL_KEYS = ("split", "subset", "seed", "size")


class ShipRuleError(SurfaceNetError):
    """An eval file is unreadable, lacks a number the rule needs, or was measured differently
    from the other; the message names the file and the key."""


@dataclass(frozen=True)
class Check:
    """One check of the rule.

    Attributes:
        lighting: ``flash`` or ``natural``.
        metric: ``rendering``, ``normal_corr`` or a map name (an RMSE).
        kind: ``lower``, ``higher`` or ``within`` (see :data:`SHIP_RULE`).
        candidate, baseline: the two means.
    """

    lighting: str
    metric: str
    kind: str
    candidate: float
    baseline: float

    @property
    def label(self) -> str:
        return f"{self.lighting} {'normal correlation' if self.metric == 'normal_corr' else self.metric + ' RMSE'}"

    @property
    def ratio(self) -> float:
        """candidate ÷ baseline; NaN where the baseline is not positive (a correlation of 0 or less)."""
        return self.candidate / self.baseline if self.baseline > 0 else math.nan

    @property
    def requirement(self) -> str:
        return {"lower": "< baseline", "higher": "> baseline", "within": f"<= {MAP_TOLERANCE:.2f}x baseline"}[self.kind]

    @property
    def passed(self) -> bool:
        if self.kind == "lower":
            return self.candidate < self.baseline
        if self.kind == "higher":
            return self.candidate > self.baseline
        return self.candidate <= MAP_TOLERANCE * self.baseline


@dataclass(frozen=True)
class Decision:
    """Every check of the rule, in :data:`SHIP_RULE`'s order, and the verdict.

    Attributes:
        candidate, baseline: the eval files compared (their model names where they have one).
        checks: one :class:`Check` per rule entry (and per :data:`WHERE_MEASURED` entry both
            files have).
        not_measured: the :data:`WHERE_MEASURED` checks left out, one file lacking the lighting.
    """

    candidate: str
    baseline: str
    checks: tuple[Check, ...]
    not_measured: tuple[str, ...] = ()

    @property
    def ship(self) -> bool:
        """True when every check passed."""
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)

    def format_table(self) -> str:
        """The checks as a text table, then one verdict line naming what failed."""
        lines = [f"candidate {self.candidate} against baseline {self.baseline}",
                 f"  {'check':<28}{'candidate':>10}{'baseline':>10}{'ratio':>8}  {'rule':<20}result"]
        for c in self.checks:
            ratio = "-" if math.isnan(c.ratio) else f"{c.ratio:.3f}"
            lines.append(f"  {c.label:<28}{c.candidate:>10.4f}{c.baseline:>10.4f}{ratio:>8}  {c.requirement:<20}"
                         f"{'pass' if c.passed else 'FAIL'}")
        for label in self.not_measured:
            lines.append(f"  {label}: not checked (not in both files; evaluate with --lighting all)")
        if self.ship:
            lines.append("SHIP: every check passed")
        else:
            lines.append(f"DO NOT SHIP: {len(self.failed)} check(s) failed: {', '.join(c.label for c in self.failed)}")
        return "\n".join(lines)


def _number(value, path: Path, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ShipRuleError(f"{path}: {key} is {value!r}, not a finite number")
    return float(value)


def read_eval_means(path: str | os.PathLike) -> tuple[dict, dict[str, dict[str, float]]]:
    """The protocol and the overall model means of a ``surfacenet eval --json-out`` file.

    Returns:
        ``(protocol, means)``: ``protocol`` holds the file's ``split``, ``subset``, ``seed``,
        ``size``, ``model_name`` and, per lighting, the sorted sample names; ``means`` is
        ``{lighting: {metric: value}}`` from each result's ``summary["all"]["model"]``, for the
        lightings and metrics :data:`SHIP_RULE` needs.

    Raises:
        ShipRuleError: the file is missing or not JSON, or a needed key or number is missing
            (the message names the file and the key).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ShipRuleError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ShipRuleError(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), list):
        raise ShipRuleError(f"{path}: no 'results' list (is it surfacenet eval --json-out's file?)")
    by_lighting = {r.get("lighting"): r for r in doc["results"] if isinstance(r, dict)}
    protocol = {key: doc.get(key) for key in _PROTOCOL_KEYS}
    protocol["model_name"] = doc.get("model_name") or doc.get("model") or doc.get("predictions")
    means: dict[str, dict[str, float]] = {}
    optional = [entry for entry in WHERE_MEASURED if entry[0] in by_lighting]
    for lighting, metric, _ in (*SHIP_RULE, *optional):
        if lighting not in by_lighting:
            raise ShipRuleError(f"{path}: no result with lighting '{lighting}' (evaluate with --lighting both or all)")
        result = by_lighting[lighting]
        where = f"results[lighting={lighting}]"
        try:
            model = result["summary"]["all"]["model"]
        except (KeyError, TypeError):
            raise ShipRuleError(f"{path}: no key {where}.summary.all.model") from None
        if metric not in model:
            raise ShipRuleError(f"{path}: no key {where}.summary.all.model.{metric}")
        means.setdefault(lighting, {})[metric] = _number(model[metric], path, f"{where}.summary.all.model.{metric}")
        samples = result.get("samples")
        if isinstance(samples, list):
            protocol[f"samples {lighting}"] = sorted(str(s.get("name")) for s in samples if isinstance(s, dict))
    return protocol, means


def ship_decision(candidate: str | os.PathLike, baseline: str | os.PathLike) -> Decision:
    """Apply the ship rule (:data:`SHIP_RULE`) to two ``surfacenet eval --json-out`` files.

    Args:
        candidate: the eval file of the model that would ship.
        baseline: the eval file of the shipped model it must beat (0.2.1's for 0.3.0).

    Returns:
        A :class:`Decision`: every check with both values, the ratio and pass/fail; ``ship``.

    Raises:
        ShipRuleError: a file lacks a needed key (named with the file), or the two were not
            measured the same way (split, subset, seed, size or the materials differ).
    """
    cand_protocol, cand = read_eval_means(candidate)
    base_protocol, base = read_eval_means(baseline)
    for key in (*_PROTOCOL_KEYS, *(k for k in cand_protocol if k.startswith("samples "))):
        if key in base_protocol and cand_protocol.get(key) != base_protocol[key]:
            if key.startswith("samples "):
                only = sorted(set(cand_protocol[key]) ^ set(base_protocol[key]))
                what = f"{key[len('samples '):]} materials differ (in one only: {', '.join(only[:5])}" + (
                    ", ...)" if len(only) > 5 else ")")
            else:
                what = f"{key} differs ({cand_protocol.get(key)!r} against {base_protocol[key]!r})"
            raise ShipRuleError(f"{candidate} and {baseline} were not measured the same way: the {what}")
    both = [e for e in WHERE_MEASURED if e[1] in cand.get(e[0], {}) and e[1] in base.get(e[0], {})]
    checks = tuple(Check(lighting, metric, kind, cand[lighting][metric], base[lighting][metric])
                   for lighting, metric, kind in (*SHIP_RULE, *both))
    missing = tuple(Check(lighting, metric, kind, math.nan, math.nan).label
                    for lighting, metric, kind in WHERE_MEASURED if (lighting, metric, kind) not in both)
    return Decision(candidate=_name(candidate, cand_protocol), baseline=_name(baseline, base_protocol), checks=checks,
                    not_measured=missing)


def _name(path, protocol: dict) -> str:
    model = protocol.get("model_name")
    return f"{path} ({model})" if model else str(path)

