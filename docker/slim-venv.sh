#!/bin/sh
# What the virtual environment VENV (/opt/dcuav, in the Dockerfile's build stages) does not need
# in a container, removed before the images copy it (docs/compose.md, "The images", says what
# each cut saves):
# - pip and setuptools: nothing installs at run time (dcuav's own wheel is installed in the
#   build stage, and copied into the images as files);
# - the Rerun viewer (rerun_cli, ~280 MB; recordings are opened on the host, and the logger
#   writes them with rerun_bindings);
# - pyarrow's Flight RPC, cloud file systems, ORC and C++ tests (rerun uses none of them:
#   nothing else links them), and the two extra copies of libarrow_python (the loader opens
#   libarrow_python.so.N, its soname; the others are for linking C++ against pyarrow);
# - test suites, C headers, and the C and Cython sources that wheels ship beside their
#   compiled modules (never read at run time; numba's are left alone);
# - the symbol tables and debug sections of every shared object that can lose them without a
#   byte of what the loader maps changing (docker/strip.py, binutils' strip).
set -eu
VENV=$1
HERE=$(dirname "$0")
SITE=$(echo "$VENV"/lib/python3*/site-packages)
# Each cut reports what it saved (the build's log: docs/compose.md quotes it).
before=$(du -sk "$SITE" | cut -f1)
total=$before
saved() {
    now=$(du -sk "$SITE" | cut -f1)
    awk -v a="$before" -v b="$now" -v what="$1" 'BEGIN {printf "slim: %-46s -%6.1f MB\n", what, (a - b) / 1024}'
    before=$now
}
rm -rf "$SITE"/pip "$SITE"/pip-*.dist-info "$SITE"/setuptools "$SITE"/setuptools-*.dist-info \
    "$SITE"/pkg_resources "$SITE"/_distutils_hack "$SITE"/distutils-precedence.pth \
    "$VENV"/bin/pip "$VENV"/bin/pip3*
saved "pip, setuptools"
rm -rf "$SITE"/rerun_cli
saved "the Rerun viewer (rerun_cli)"
rm -rf "$SITE"/pyarrow/libarrow_flight.so* "$SITE"/pyarrow/libarrow_python_flight.so* \
    "$SITE"/pyarrow/_flight.* "$SITE"/pyarrow/libarrow_s3.so* "$SITE"/pyarrow/_s3fs.* \
    "$SITE"/pyarrow/_gcsfs.* "$SITE"/pyarrow/_azurefs.* "$SITE"/pyarrow/_hdfs.* \
    "$SITE"/pyarrow/_orc.* "$SITE"/pyarrow/_dataset_orc.* "$SITE"/pyarrow/_pyarrow_cpp_tests.*
saved "pyarrow's Flight, file systems, ORC, C++ tests"
rm -rf "$SITE"/pyarrow/libarrow_python.so "$SITE"/pyarrow/libarrow_python.so.*.*.* \
    "$SITE"/pyarrow/libarrow_python_parquet_encryption.so \
    "$SITE"/pyarrow/libarrow_python_parquet_encryption.so.*.*.*
saved "pyarrow's extra copies of libarrow_python"
rm -rf "$SITE"/pyarrow/tests "$SITE"/numpy/_core/tests "$SITE"/numpy/*/tests "$SITE"/numpy/tests \
    "$SITE"/matplotlib/tests "$SITE"/mpl_toolkits/*/tests "$SITE"/numba/tests "$SITE"/llvmlite/tests
saved "test suites"
rm -rf "$SITE"/pyarrow/include "$SITE"/pyarrow/src "$SITE"/numpy/_core/include
find "$SITE" -path "$SITE/numba" -prune -o -type f \( -name '*.pyx' -o -name '*.pxd' \
    -o -name '*.pxi' -o -name '*.c' -o -name '*.cc' -o -name '*.cpp' -o -name '*.h' \
    -o -name '*.hpp' \) -exec rm -f {} +
saved "C headers, C and Cython sources"
python3 "$HERE"/strip.py "$SITE"
saved "symbols and debug sections (strip)"
du -sk "$SITE" | awk -v t="$total" '{printf "slim: %s %.0f MB (was %.0f MB)\n", $2, $1 / 1024, t / 1024}'
