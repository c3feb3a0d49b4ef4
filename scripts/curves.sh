#!/usr/bin/env bash
# Learning curves at equal wall-clock budget (issue: pick the 0.3.0 recipe by curves).
#
#   scripts/curves.sh SECONDS NAME [NAME ...]
#
# Trains each named candidate for SECONDS of wall-clock time, one after the other (one run at a
# time, the machine otherwise quiet), in runs/curves/NAME: a run that already has a checkpoint
# is resumed, so calling this again adds the same budget to every candidate. The run is stopped
# with SIGINT, which makes `surfacenet train` write last.pt and exit 130. Then
#   python scripts/learning_curves.py runs/curves/* -o docs/images/curves.png
# plots validation normal correlation and rendering RMSE against samples seen.
set -uo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
INIT=${INIT:-models/checkpoints/surfacenet-compact.pt}
budget=$1
shift
# Validation every 500 steps (3,000 samples at batch 6) gives a curve point every few minutes.
common=(--preset compact-cpu --set validation.every=500 -q)

# compact-cpu's sources plus the pool's four families (weights by family size; 256 px in memory:
# 1.2 GiB), as one JSON value without spaces (the candidate's arguments are split on spaces).
pool_sources() {
  local pool=$PWD/data/pool
  printf '%s' '[{"type":"procedural","weight":1.0,"pool_size":48,"refresh_every":2,"resolution":256},' \
    '{"type":"material_folder","path":"pbr","split":"pbr","weight":0.6},' \
    '{"type":"deschaintre","path":"des19/gt","input_path":"des19/input","split":"des19","weight":0.4,"authors_share":0.5,"stored_photo_share":0.3},' \
    "{\"type\":\"material_folder\",\"path\":\"$pool/redeclipse\",\"weight\":0.4,\"max_size\":256}," \
    "{\"type\":\"material_folder\",\"path\":\"$pool/0ad_terrain\",\"weight\":0.2,\"max_size\":256}," \
    "{\"type\":\"material_folder\",\"path\":\"$pool/0ad_model\",\"weight\":0.15,\"max_size\":256}," \
    "{\"type\":\"material_folder\",\"path\":\"$pool/supertuxkart\",\"weight\":0.05,\"max_size\":256}]"
}

candidate_args() {
  case "$1" in
    default-init) echo "--init-from $INIT" ;;                      # the default preset from 0.2.1
    default-scratch) echo "" ;;                                      # the default preset from scratch
    skips-init) echo "--init-from $INIT --set generator.encoder_skips=true" ;;  # + encoder skips
    # A continuation at a quarter of the learning rate: from 0.2.1's weights, 2e-4 first made
    # every map worse (docs/training-log.md, session 6).
    lowlr-init) echo "--init-from $INIT --set optimizer.lr=5e-5" ;;
    skips-scratch) echo "--set generator.encoder_skips=true" ;;
    # Light-offset input channels, branched from the long run's weights ($BRANCH: its last.pt, the
    # weight average with its own BatchNorm statistics): the same function at step 0.
    light-branch) echo "--init-from ${BRANCH:-runs/curves/default-init/last.pt} --set generator.light_channels=3" ;;
    # A fork of the long run (its optimizer, schedule and step; the same data stream) with every
    # flash photo in the paper's setting, the flash over the crop: does the tile-faithful
    # placement cost the centred-flash validation? (docs/training-log.md, session 10)
    centred-branch) echo "--fork ${FORK:-runs/curves/light-branch/last.pt} --set data.scenes.placement.centre_probability=1.0" ;;
    # A fork of centred-branch at step 47,800 with each sample's roughness shifted in logit space
    # (uniform in [-1, 1]): its fit of the training materials' roughness did not carry over to
    # validation ones (0.129 vs 0.185 RMSE; docs/training-log.md, session 11).
    roughshift-branch) echo "--fork ${FORK:-runs/curves/centred-branch/fork-point.pt} --set data.augment.roughness_shift=[-1,1]" ;;
    # A fork of roughshift-branch at step 58,000 with each material's albedo brightened or darkened
    # (log-uniform gain in [0.5, 2]), testing whether the look of a material sets the albedo level
    # the model gives it. It does not; the level follows the photo's light, and the fork did worse
    # over 3,000 steps (docs/training-log.md, session 12).
    albedo-branch) echo "--fork ${FORK:-runs/curves/roughshift-branch/fork-point.pt} --set data.augment.albedo_gain=[0.5,2] ${FORK_ARGS:-}" ;;
    # Issue 13 item 6: a fork of roughshift-branch at step 76,000 that shows each material from
    # 4x closer to 2x farther (crop windows log-uniform in [0.25, 2] of the crop side), so relief
    # 4-8x wider than the training materials' is in training. Both it and the control (the long
    # run resumed with RESUME_ARGS="--set steps=80000") stay in the 192/256 crop phase (the last
    # 5 % of 80,000 steps) on the same data stream. It beat the control and is the long run since
    # (resumed with RESUME_ARGS="--set steps=84000"; docs/training-log.md, session 14).
    zoom-branch) echo "--fork ${FORK:-runs/curves/roughshift-branch/fork-point-76000.pt} --set steps=80000 --set data.augment.scale_range=[0.25,2]" ;;
    # The long run's recipe of session 15 (light channels, every flash over the crop, the
    # roughness shift, the zoom range, an 84,000-step cosine), from 0.2.1's weights: session 15
    # found runs/ gone with the zoom-branch lineage in it, and restarted it this way. The long run
    # until step 19,227 (session 17), when tile-branch replaced it.
    recipe-init) echo "--init-from $INIT --set data.scenes.placement.centre_probability=1.0" ;;
    # Issue 12 item 3 at equal budget: a fork of recipe-init at step 13,000 with a quarter of the
    # flash photos tiles of larger phone photos (centre_probability 0.75; the rest of the placement
    # as TilePlacement's defaults), against recipe-init's own steps 13,000-19,227 (sessions 16-17):
    # not worse on validation or on whole phone photos, so it is the compact-cpu preset and the
    # long run since step 19,230.
    tile-branch) echo "--fork ${FORK:-runs/curves/recipe-init/fork-point-13000.pt} --set data.scenes.placement.centre_probability=0.75" ;;
    # Issue 29 item 3 at equal budget: a fork of the long run's committed checkpoint (step 26,633)
    # with the real-material pool of make data (551 materials, data/pool/; docs/material-pool.md)
    # beside today's sources, against tile-branch's own steps from the same checkpoint (session 18).
    pool-branch) echo "--fork ${FORK:-models/checkpoints/long-run.pt} --set data.scenes.placement.centre_probability=0.75 --set data.sources=$(pool_sources)" ;;
    *) echo "unknown candidate $1 (default-init, default-scratch, skips-init, lowlr-init, skips-scratch, light-branch, centred-branch, roughshift-branch, albedo-branch, zoom-branch, recipe-init, tile-branch, pool-branch)" >&2
       return 1 ;;
  esac
}

# The long run's slim checkpoint and its validation records, committed at the end of each session
# (scripts/save_long_run.sh) so that a machine without runs/ resumes it and keeps its curve
# (session 15 found runs/ gone and a 613 k-sample lineage with it).
# tile-branch: session 18's pool-branch rendered whole phone photos worse (docs/training-log.md).
LONG_RUN=${LONG_RUN:-tile-branch}
LONG_RUN_CHECKPOINT=${LONG_RUN_CHECKPOINT:-models/checkpoints/long-run.pt}
LONG_RUN_VALIDATION=${LONG_RUN_CHECKPOINT%.pt}.validation.jsonl

for name in "$@"; do
  out=runs/curves/$name
  args=$(candidate_args "$name") || exit 2
  if [ ! -f "$out/last.pt" ] && [ "$name" = "$LONG_RUN" ] && [ -f "$LONG_RUN_CHECKPOINT" ]; then
    echo "$(date -u +%H:%M:%S) $name: no $out/last.pt; resuming the committed $LONG_RUN_CHECKPOINT"
    mkdir -p "$out"
    if [ -f "$LONG_RUN_VALIDATION" ] && [ ! -f "$out/metrics.jsonl" ]; then
      cp "$LONG_RUN_VALIDATION" "$out/metrics.jsonl"
    fi
    # The pool's folders are absolute paths in the checkpoint's config: name this checkout's again
    # (make data builds them).
    pool=()
    if [ "$name" = pool-branch ]; then pool=(--set "data.sources=$(pool_sources)"); fi
    # shellcheck disable=SC2206
    cmd=("$BIN/surfacenet" train --resume "$LONG_RUN_CHECKPOINT" -o "$out" -q "${pool[@]}" ${RESUME_ARGS:-})
  elif [ -f "$out/last.pt" ]; then
    # RESUME_ARGS (e.g. "--set checkpoint.weights_every=2000") changes a resumed run's config;
    # the change stays in its checkpoints.
    # shellcheck disable=SC2206
    cmd=("$BIN/surfacenet" train --resume "$out/last.pt" -q ${RESUME_ARGS:-})
  elif [[ $args == --fork* ]]; then
    # A fork continues another run's checkpoint, config and all, into its own folder.
    read -r _ from rest <<< "$args"
    # shellcheck disable=SC2206
    cmd=("$BIN/surfacenet" train --resume "$from" -o "$out" -q $rest)
  else
    # shellcheck disable=SC2206
    cmd=("$BIN/surfacenet" train "${common[@]}" -o "$out" $args)
  fi
  echo "$(date -u +%H:%M:%S) $name: ${cmd[*]} (for ${budget} s)"
  timeout -s INT -k 120 "$budget" "${cmd[@]}"
  status=$?
  # 124/130: stopped by the budget (the checkpoint is written); 0: the run reached its last step.
  if [ "$status" -ne 0 ] && [ "$status" -ne 124 ] && [ "$status" -ne 130 ]; then
    echo "$name: training failed (exit $status)" >&2
  fi
done
