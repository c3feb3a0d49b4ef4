"""Print the loss-ablation tables (docs/ablation.md) from runs of ``scripts/ablation.sh``.

    python scripts/ablation_table.py runs/ablation runs/ablation-s1     # seeds 0 and 1

Reads ``RUN_DIR/<row>/eval.json`` (``surfacenet eval --json-out``) for the rows L1, Lsup, L_synth
and L_real of every folder given, and prints Markdown tables of the validation RMSEs (flash,
all materials): one per folder, then the mean over the folders that have the row, with the
rendering RMSE of each folder beside it. The trivial baseline is the last row.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROWS = (("L1", "L1"), ("Lsup", "L_sup"), ("L_synth", "L (synth)"), ("L_real", "L (real)"))
COLUMNS = ("diffuse", "normal", "roughness", "specular", "rendering")


def summary(path: Path, group: str = "all") -> dict:
    doc = json.loads(path.read_text())
    (result,) = [r for r in doc["results"] if r["lighting"] == "flash"]
    return result["summary"][group]


def _header(extra: str = "") -> list[str]:
    cols = list(COLUMNS) + ([extra] if extra else [])
    return ["| row | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]


def tables(roots: list[Path], group: str = "all") -> str:
    out, baseline = [], None
    found: dict[str, list[dict]] = {key: [] for key, _ in ROWS}
    for root in roots:
        lines = _header()
        for key, label in ROWS:
            path = root / key / "eval.json"
            if not path.is_file():
                lines.append(f"| {label} | " + " | ".join("–" for _ in COLUMNS) + " |")
                continue
            s = summary(path, group)
            baseline = s["baseline"]
            found[key].append(s["model"])
            lines.append(f"| {label} | " + " | ".join(f"{s['model'][c]:.4f}" for c in COLUMNS) + " |")
        out.append(f"{root} ({group}):\n\n" + "\n".join(lines))
    if len(roots) > 1:
        lines = _header("rendering per run")
        for key, label in ROWS:
            runs = found[key]
            if not runs:
                continue
            mean = {c: sum(r[c] for r in runs) / len(runs) for c in COLUMNS}
            each = ", ".join(f"{r['rendering']:.4f}" for r in runs)
            lines.append(f"| {label} (n={len(runs)}) | " + " | ".join(f"{mean[c]:.4f}" for c in COLUMNS)
                         + f" | {each} |")
        if baseline is not None:
            lines.append("| trivial baseline | " + " | ".join(f"{baseline[c]:.4f}" for c in COLUMNS) + " | |")
        out.append(f"mean over {', '.join(map(str, roots))} ({group}):\n\n" + "\n".join(lines))
    return "\n\n".join(out)


if __name__ == "__main__":
    folders = [Path(p) for p in (sys.argv[1:] or ["runs/ablation"])]
    print(tables(folders))
