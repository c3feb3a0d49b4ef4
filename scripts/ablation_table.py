"""Print the loss-ablation table (docs/ablation.md) from the runs of ``scripts/ablation.sh``.

    python scripts/ablation_table.py runs/ablation

Reads ``RUN_DIR/<row>/eval.json`` (``surfacenet eval --json-out``) for the rows L1, Lsup, L_synth
and L_real and prints a Markdown table of the mean validation RMSEs (all materials, flash), with
the trivial baseline as the last row.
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


def table(root: Path, group: str = "all") -> str:
    lines = ["| row | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    baseline = None
    for key, label in ROWS:
        path = root / key / "eval.json"
        if not path.is_file():
            lines.append(f"| {label} | " + " | ".join("–" for _ in COLUMNS) + " |")
            continue
        s = summary(path, group)
        baseline = s["baseline"]
        lines.append(f"| {label} | " + " | ".join(f"{s['model'][c]:.4f}" for c in COLUMNS) + " |")
    if baseline is not None:
        lines.append("| trivial baseline | " + " | ".join(f"{baseline[c]:.4f}" for c in COLUMNS) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/ablation")
    for group in ("all", "des19", "pbr"):
        print(f"\n{group}:\n")
        print(table(root, group))
