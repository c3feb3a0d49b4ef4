"""Does a candidate model meet the ship rule against the shipped one? Prints the table; exit 0 ship.

    surfacenet eval --model CANDIDATE.onnx --split configs/split.json --data ../shared/data \\
        --lighting all --json-out candidate.json              # and the same for the baseline
    .venv/bin/python scripts/ship_check.py candidate.json baseline.json

The rule (``surfacenet_cli.training.ship_rule``; docs/development.md, "Shipping a model"): flash
and natural rendering RMSE below the baseline's, flash normal correlation above it, and no map
RMSE under either lighting more than 5 % above the baseline's, on the means over all materials.

Exit status: 0 every check passed; 1 a check failed, or a file is unusable (one ``error:`` line
on stderr naming the file and the key); 2 usage error.
"""

from __future__ import annotations

import argparse
import sys

from surfacenet_cli.training.ship_rule import ShipRuleError, ship_decision


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("candidate", help="surfacenet eval --json-out file of the model that would ship")
    parser.add_argument("baseline", help="the same of the shipped model it must beat (0.2.1's)")
    args = parser.parse_args(argv)
    try:
        decision = ship_decision(args.candidate, args.baseline)
    except ShipRuleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(decision.format_table())
    return 0 if decision.ship else 1


if __name__ == "__main__":
    sys.exit(main())
