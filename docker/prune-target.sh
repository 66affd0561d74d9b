#!/bin/sh
# After `pip install --target TARGET` of the recording dependencies (Dockerfile): remove from
# TARGET every distribution the flight venv VENV has already (numpy, ...: pip --target
# installs the whole tree), so that the full image adds only what the logger needs, once.
set -eu
TARGET=$1
VENV=$2
SITE=$(echo "$VENV"/lib/python3*/site-packages)
for info in "$SITE"/*.dist-info; do
    dist=$(basename "$info" | sed 's/-[^-]*\.dist-info$//')
    for installed in "$TARGET"/"$dist"-*.dist-info; do
        [ -e "$installed" ] || continue
        # the distribution's files, as its RECORD lists them (top-level names only)
        cut -d, -f1 "$installed/RECORD" | cut -d/ -f1 | sort -u | while read -r top; do
            case "$top" in ""|.|..|*/*) continue ;; esac  # ../bin/...: scripts, gone below
            rm -rf "${TARGET:?}/$top"
        done
        rm -rf "$installed"
    done
done
rm -rf "$TARGET"/bin
