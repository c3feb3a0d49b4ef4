#!/usr/bin/env bash
# The paper's Table 4 loss ablation at an equal, small budget (docs/ablation.md).
# Four runs of the compact generator from scratch, same seed, data, schedule and steps; only the
# loss differs. Then each is exported and evaluated on the validation split (flash light).
#   STEPS=600 bash scripts/ablation.sh        # about 4 x 15 min on 2 CPU cores
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-600}
OUT=${OUT:-runs/ablation}
BIN=.venv/bin
common=(--preset compact-cpu --steps "$STEPS" --seed 0 -q
        --set crop_size=128 --set validation.every=0 --set loss.adversarial_start=0
        --set schedule.warmup_steps=50)
declare -A variants=(
  [L1]="--set loss.beta=0 --set loss.adversarial=false"
  [Lsup]="--set loss.adversarial=false"
  [L_synth]="--set loss.real_stream=false"
  [L_real]=""
)
for name in L1 Lsup L_synth L_real; do
  # shellcheck disable=SC2086
  $BIN/surfacenet train "${common[@]}" -o "$OUT/$name" ${variants[$name]}
  $BIN/surfacenet export "$OUT/$name/last.pt" -o "$OUT/$name/model.onnx"
  $BIN/surfacenet eval --model "$OUT/$name/model.onnx" --split configs/split.json --data ../shared/data \
      --lighting flash --no-msssim -q --json-out "$OUT/$name/eval.json"
done
