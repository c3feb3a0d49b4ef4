#!/usr/bin/env bash
# Commit-ready copy of the long run (see scripts/curves.sh): its last.pt as a slim checkpoint
# (weights with the weight average folded in, step, schedule, data stream; no Adam moments) and
# its validation records, replacing the previous session's files.
#
#   scripts/save_long_run.sh [RUN_DIR]        # relative to the repository; default runs/curves/tile-branch
#
# A machine without runs/ then resumes it: `scripts/curves.sh SECONDS tile-branch`.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
run=${1:-runs/curves/${LONG_RUN:-tile-branch}}
target=${LONG_RUN_CHECKPOINT:-models/checkpoints/long-run.pt}
validation=${target%.pt}.validation.jsonl
"$BIN/python" scripts/slim_checkpoint.py "$run/last.pt" "$target"
# Only the validation records (a few kB each): the per-step loss lines would be megabytes.
"$BIN/python" - "$run/metrics.jsonl" "$validation" <<'PY'
import json
import os
import sys

source, target = sys.argv[1], sys.argv[2]
records = [line for line in open(source) if "validation" in json.loads(line)]
with open(target + ".tmp", "w") as out:
    out.writelines(records)
os.replace(target + ".tmp", target)
print(f"{target} ({len(records)} validation records)")
PY
