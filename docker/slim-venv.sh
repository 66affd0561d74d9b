#!/bin/sh
# What an installed tree DIR (the venv's site-packages, or pip's --target folder) does not
# need in a container (run in the Dockerfile's build stages): the Rerun viewer (rerun_cli,
# ~280 MB; recordings are opened on the host, and the logger writes them with rerun_bindings),
# pyarrow's Flight RPC, cloud file systems, ORC and C++ tests (rerun uses none of them: nothing
# else links them), test suites and C headers that wheels ship, and pip's own cache.
set -eu
SITE=$1
rm -rf "$SITE"/rerun_cli
rm -rf "$SITE"/pyarrow/include "$SITE"/pyarrow/tests "$SITE"/pyarrow/libarrow_flight.so* \
    "$SITE"/pyarrow/libarrow_python_flight.so* "$SITE"/pyarrow/_flight.* \
    "$SITE"/pyarrow/libarrow_s3.so* "$SITE"/pyarrow/_s3fs.* "$SITE"/pyarrow/_gcsfs.* \
    "$SITE"/pyarrow/_azurefs.* "$SITE"/pyarrow/_hdfs.* "$SITE"/pyarrow/_orc.* \
    "$SITE"/pyarrow/_dataset_orc.* "$SITE"/pyarrow/_pyarrow_cpp_tests.*
rm -rf "$SITE"/numpy/_core/include "$SITE"/numpy/_core/tests "$SITE"/numpy/*/tests \
    "$SITE"/numpy/tests "$SITE"/matplotlib/tests "$SITE"/numba/tests "$SITE"/llvmlite/tests
du -sm "$SITE" | awk '{print "slim: " $2 " " $1 " MB"}'
