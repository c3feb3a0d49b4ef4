#!/usr/bin/env bash
# Capture every photo under a folder (recursively) into one output folder, resumably.
#
#   examples/scripts/batch_folder.sh PHOTOS_DIR [OUT_DIR] [FORMAT]
#
# FORMAT is png (default), png16, tiff, exr or exr32. Re-running the script after an
# interruption skips photos whose four maps already exist (--skip-existing), so a batch can be
# resumed at any time; a photo cut off half-way has no maps (they are renamed into place only
# once all are written) and is done again.
#
# Outputs: OUT_DIR/<photo stem>_{diffuse,normal,roughness,specular}.<ext>. Photos with the same
# stem in different subfolders would collide in OUT_DIR; capture refuses those, naming both,
# and processes the rest. Without -o, maps are written beside each photo instead.
#
# Exit status: that of surfacenet capture: 0 all photos done, 1 some failed (listed at the end
# on stderr, the others were still processed), 2 usage error.
#
# Environment: SURFACENET (the command, default "surfacenet"; e.g. .venv/bin/surfacenet),
# SURFACENET_MODEL (the ONNX generator, else the shipped model), SURFACENET_MAX_PIXELS.
set -euo pipefail

if [[ $# -lt 1 || $# -gt 3 ]]; then
    echo "usage: $0 PHOTOS_DIR [OUT_DIR] [FORMAT]" >&2
    exit 2
fi
photos=$1
out=${2:-${photos%/}_maps}
format=${3:-png}
surfacenet=${SURFACENET:-surfacenet}

status=0
"$surfacenet" capture "$photos" --recursive -o "$out" --format "$format" --skip-existing || status=$?
if [[ $status -eq 0 ]]; then
    echo "maps in $out" >&2
fi
exit "$status"
