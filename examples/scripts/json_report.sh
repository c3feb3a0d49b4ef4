#!/usr/bin/env bash
# Run surfacenet capture with --json and summarise the records with jq.
#
#   examples/scripts/json_report.sh PATH... [capture options]
#   e.g. examples/scripts/json_report.sh photos/ -o maps --format exr
#
# --json prints one JSON object per input on stdout, as soon as that input is done:
#   {"input": "photos/a.jpg", "status": "ok", "outputs": {"diffuse": "maps/a_diffuse.exr", ...},
#    "seconds": 1.93, "error": null, "width": 2048, "height": 1536, "tiles": 12}
# status is "ok", "skipped" (--skip-existing and all maps present) or "error" (then "error"
# holds the one-line reason, also printed on stderr).
#
# The records are kept in capture.jsonl (one per line); the script prints the failures as
# "input<TAB>reason" lines and a summary, and exits with capture's status (0 all done, 1 some
# failed, 2 usage error). Needs jq.
#
# Environment: SURFACENET (the command, default "surfacenet"), SURFACENET_MODEL,
# REPORT (where the records go, default capture.jsonl).
set -euo pipefail

if [[ $# -lt 1 ]]; then
    echo "usage: $0 PATH... [capture options]" >&2
    exit 2
fi
command -v jq > /dev/null || { echo "$0: jq is not installed" >&2; exit 2; }
surfacenet=${SURFACENET:-surfacenet}
report=${REPORT:-capture.jsonl}

status=0
"$surfacenet" capture --json --quiet "$@" > "$report" || status=$?

# Failures, one per line.
jq -r 'select(.status == "error") | "\(.input)\t\(.error)"' "$report"

# Counts per status, total and mean seconds of the photos actually processed.
jq -rs '
  (map(select(.status == "ok"))) as $ok
  | "photos: \(length)  ok: \($ok | length)  skipped: \(map(select(.status == "skipped")) | length)"
    + "  failed: \(map(select(.status == "error")) | length)"
    + (if ($ok | length) > 0
       then "  seconds: \($ok | map(.seconds) | add | . * 100 | round / 100)"
            + " (\($ok | map(.seconds) | add / length | . * 100 | round / 100) per photo)"
       else "" end)
' "$report" >&2

exit "$status"
