#!/usr/bin/env bash
# The paper's Table 4 loss ablation at an equal, small budget (docs/ablation.md).
# Four runs of the compact generator from scratch, same seed, data, schedule and steps; only the
# loss differs. Then each is exported and evaluated on the validation split (flash light).
#   STEPS=800 bash scripts/ablation.sh        # 4 runs, 9-13 min each on one CPU core
# ALPHA (default 0.015, the shipped model's) weights the adversarial rows; ALPHA=0.2 is the paper's.
# SEED (default 0) seeds initialisation and data; ROWS picks rows; OUT is the runs folder.
# The architecture and losses are pinned (the compact generator as in the paper, with ASPP image
# pooling, every map weighing 1, no rendering loss, one crop size, the adversarial part on every
# step), so that preset changes do not move the table.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-800}
SEED=${SEED:-0}
ALPHA=${ALPHA:-0.015}
OUT=${OUT:-runs/ablation}
BIN=.venv/bin
common=(--preset compact-cpu --steps "$STEPS" --seed "$SEED" -q --threads 1
        --set generator.aspp_image_pooling=true --set 'loss.map_weights={"diffuse": 1, "normal": 1, "roughness": 1, "specular": 1}'
        --set discriminator.base=32 --set loss.rendering_weight=0 --set ema_decay=0
        --set crop_size=128 --set crop_schedule=[] --set loss.adversarial_every=1
        --set validation.every=0 --set loss.adversarial_start=0
        --set schedule.warmup_steps=50 --set loss.alpha="$ALPHA" --set data.num_workers=0)
declare -A variants=(
  [L1]="--set loss.beta=0 --set loss.adversarial=false"
  [Lsup]="--set loss.adversarial=false"
  [L_synth]="--set loss.real_stream=false"
  [L_real]=""
)
# The two rows the bar compares first; a finished run (eval.json present) is not repeated.
for name in ${ROWS:-Lsup L_real L_synth L1}; do
  [[ -f "$OUT/$name/eval.json" ]] && continue
  # shellcheck disable=SC2086
  $BIN/surfacenet train "${common[@]}" -o "$OUT/$name" ${variants[$name]}
  $BIN/surfacenet export "$OUT/$name/last.pt" -o "$OUT/$name/model.onnx"
  $BIN/surfacenet eval --model "$OUT/$name/model.onnx" --split configs/split.json --data ../shared/data \
      --lighting flash --no-msssim -q --json-out "$OUT/$name/eval.json"
done
