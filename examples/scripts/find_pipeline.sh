#!/usr/bin/env bash
# Feed surfacenet capture a list of photos chosen with find, split over parallel workers.
#
#   examples/scripts/find_pipeline.sh ROOT OUT_DIR [WORKERS]
#
# Selects the JPEG and PNG files under ROOT modified in the last 7 days (edit the find
# expression to taste) and pipes their paths into `surfacenet capture -`, which reads one path
# per line from stdin. Paths may contain spaces, ';' and non-ASCII characters; they must not
# contain newlines.
#
# With WORKERS > 1 the same list goes to every worker and each takes its own deterministic
# share with --shard I/N (the split depends only on the list, not on its order, so the same
# command works as N tasks of a job array on N machines). Each worker gets one onnxruntime
# thread (--threads 1) so the workers do not fight over cores.
#
# Exit status: 0 if every worker succeeded, 1 if any photo failed (each worker lists its
# failures on stderr), 2 on a usage error.
#
# Environment: SURFACENET (the command, default "surfacenet"), SURFACENET_MODEL.
set -euo pipefail

if [[ $# -lt 2 || $# -gt 3 ]]; then
    echo "usage: $0 ROOT OUT_DIR [WORKERS]" >&2
    exit 2
fi
root=$1
out=$2
workers=${3:-1}
surfacenet=${SURFACENET:-surfacenet}

list_photos() {
    find "$root" -type f \( -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' \) -mtime -7 -print
}

if [[ $workers -le 1 ]]; then
    list_photos | "$surfacenet" capture - -o "$out" --skip-existing
    exit $?
fi

# The list is made once, so every worker shards exactly the same list.
list=$(mktemp)
trap 'rm -f "$list"' EXIT
list_photos > "$list"

pids=()
for ((i = 0; i < workers; i++)); do
    "$surfacenet" capture - -o "$out" --skip-existing --shard "$i/$workers" --threads 1 --quiet < "$list" &
    pids+=($!)
done
status=0
for pid in "${pids[@]}"; do
    rc=0
    wait "$pid" || rc=$?
    if [[ $rc -gt $status ]]; then
        status=$rc
    fi
done
exit "$status"
