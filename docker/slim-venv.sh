#!/bin/sh
# What the image's virtual environment VENV does not need (run in the Dockerfile's build stage):
# the Rerun viewer (rerun_cli: ~280 MB; recordings are opened on the host, and the logger
# writes them with rerun_bindings), the test suites and C headers that wheels ship, and
# compiled bytecode of pip itself. If the build stage has `strip` (binutils), the debug symbols
# of the shared libraries go too.
set -eu
VENV=$1
SITE=$(echo "$VENV"/lib/python3*/site-packages)
rm -rf "$SITE"/rerun_cli "$VENV"/bin/rerun
rm -rf "$SITE"/pyarrow/include "$SITE"/pyarrow/tests "$SITE"/numpy/_core/include \
    "$SITE"/numpy/_core/tests "$SITE"/numpy/*/tests "$SITE"/numpy/tests "$SITE"/matplotlib/tests \
    "$SITE"/pandas/tests "$SITE"/numba/tests "$SITE"/llvmlite/tests
if command -v strip >/dev/null 2>&1; then
    find "$SITE" -name '*.so*' -type f -exec strip --strip-unneeded {} +
fi
du -sm "$SITE" | awk '{print "slim-venv: site-packages " $1 " MB"}'
