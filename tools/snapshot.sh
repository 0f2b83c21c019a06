#!/usr/bin/env bash
# A clean copy of HEAD in DIR, its commit named in DIR/SOURCE_COMMIT (ppt.versions records it).
# For running a committed version elsewhere while the working tree holds other changes:
#   tools/snapshot.sh .snapshot && (cd .snapshot && PYTHONPATH=$PWD python experiments/results.py ...)
set -euo pipefail
dir=${1:?usage: tools/snapshot.sh DIR}
rm -rf "$dir" && mkdir -p "$dir"
git archive HEAD | tar -x -C "$dir"
git rev-parse HEAD > "$dir/SOURCE_COMMIT"
echo "$dir: $(cat "$dir/SOURCE_COMMIT")"
