# The dcuav images, two targets of this file:
#   flight (dcuav-flight:0.1.0): the router, GCU and UAV services (`dcuav router|gcu|uav`), with
#     the compiled kernels; a whole run without a recording in one container (the default
#     command, `dcuav run case2 --no-record`);
#   recording (dcuav:0.1.0, the last stage): the logger service (`dcuav record`), `dcuav
#     report` and `dcuav auth`: rerun-sdk and matplotlib, and no numba (the logger never runs
#     the kernels). A recorded run is the compose stack: both images.
# docker-compose.yml builds both (one service each) and runs each service in the image that has
# what it imports. Each image carries only its own virtual environment /opt/dcuav, slimmed
# (docker/slim-venv.sh: no pip, no viewer, no tests or sources, shared objects stripped).
#
#   docker build --target flight -t dcuav-flight:0.1.0 .     # with a registry: python:3.11-slim
#   docker run --rm -v "$PWD/runs:/runs" dcuav-flight:0.1.0  # dcuav run case2 --no-record ...
#   docker build -t dcuav:0.1.0 .
#
# Without a registry (`make compose`, docs/compose.md): the base is a Debian bookworm minbase
# made by debootstrap (docker/build-base.sh) and every dependency comes from a wheelhouse made
# on the host (docker/wheels/, `make wheels`), installed with pip's --no-index:
#
#   docker build --build-arg BASE_IMAGE=dcuav-base:bookworm \
#     --build-arg PIP_INSTALL_ARGS="--no-index --find-links /wheels" -t dcuav:0.1.0 .
#
# Installed from the project's own pyproject.toml, the runtime dependencies only (no test
# extra). The dependencies are installed before the sources are copied (a change of the code
# rebuilds only the small layers), in build stages of their own (with binutils, for strip), so
# that neither the wheelhouse, the sources, pip nor the build tools are in the images. Written
# for the classic builder too (Docker 20.10 without BuildKit): no RUN --mount, no heredocs. (A
# build argument is declared again in every stage that uses it: stages do not inherit them.)
ARG BASE_IMAGE=python:3.11-slim

# The build stages' tools: binutils (strip, for docker/slim-venv.sh), from the base's Debian
# archive (the one network access of the build besides pip's), then the wheelhouse and scripts.
FROM ${BASE_IMAGE} AS tools
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    DEBIAN_FRONTEND=noninteractive
RUN apt-get update \
    && apt-get install -y --no-install-recommends binutils \
    && apt-get clean \
    && rm -rf /var/lib/apt/lists/*
# Empty but for a README unless `make wheels` filled it (then PIP_INSTALL_ARGS points pip here).
COPY docker/wheels/ /wheels/
COPY pyproject.toml docker/deps.py docker/slim-venv.sh docker/strip.py /build/
# The build stages' images (untagged, kept by the classic builder as its cache) carry this label:
# `docker image prune --filter label=org.dcuav.stage` removes them (`make compose-clean`).
LABEL org.dcuav.stage=build

# The flight image's dependencies, into its venv (imported once: a stripped library that did
# not load would stop the build here).
FROM tools AS flight-deps
ARG PIP_INSTALL_ARGS=""
RUN python3 -m venv /opt/dcuav \
    && python3 /build/deps.py flight /build/pyproject.toml > /build/flight.txt \
    && /opt/dcuav/bin/python -m pip install $PIP_INSTALL_ARGS -r /build/flight.txt \
    && /bin/sh /build/slim-venv.sh /opt/dcuav \
    && /opt/dcuav/bin/python -c "import numpy, numba, zenoh, msgpack; numba.njit(lambda: 1)()"

# The project, from its sources: its wheel, installed under /staging as it lies in /opt/dcuav
# (the package, its metadata and the `dcuav` script), which both images copy.
FROM tools AS build
ARG PIP_INSTALL_ARGS=""
WORKDIR /src
COPY pyproject.toml README.md __init__.py ./
COPY common/ common/
COPY gcu/ gcu/
COPY uav/ uav/
COPY scenarios/ scenarios/
RUN python3 -m venv /opt/dcuav \
    && /opt/dcuav/bin/python -m pip wheel --no-deps $PIP_INSTALL_ARGS --wheel-dir /dist . \
    && /opt/dcuav/bin/python -m pip install --no-deps --no-index --prefix /staging /dist/*.whl

# What both images share: the environment and the user the services run as (compose runs them
# under the host's uid, to own ./runs), the health check.
FROM ${BASE_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/dcuav/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    NUMBA_CACHE_DIR=/var/cache/dcuav/numba
RUN groupadd --gid 1000 dcuav \
    && useradd --uid 1000 --gid dcuav --create-home --shell /usr/sbin/nologin dcuav \
    && mkdir /runs \
    && chown dcuav:dcuav /runs
# Healthy: a router listens on its endpoint, a GCU, UAV or logger holds a connection to its
# router (`dcuav health`, reading /proc; no bus traffic).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 CMD ["dcuav", "health"]

FROM runtime AS flight
COPY --from=flight-deps /opt/dcuav /opt/dcuav
COPY --from=build /staging/ /opt/dcuav/
# The model and planner kernels (numba) are compiled here, once, into NUMBA_CACHE_DIR
# (site-packages is not writable at run time, and without a writable cache every process
# would compile them again, ~10 s each); the cache stays writable for any uid compose uses.
RUN python -m dcuav.uav.planner_kernel \
    && chmod -R a+rwX /var/cache/dcuav
USER dcuav
WORKDIR /home/dcuav
ENTRYPOINT ["dcuav"]
CMD ["run", "case2", "--no-record", "--out", "/runs/case2"]

# The recording image's dependencies, into its own venv (numpy, zenoh, msgpack again: the
# images share no venv, so that this one carries no numba and no llvmlite).
FROM tools AS recording-deps
ARG PIP_INSTALL_ARGS=""
RUN python3 -m venv /opt/dcuav \
    && python3 /build/deps.py recording /build/pyproject.toml > /build/recording.txt \
    && /opt/dcuav/bin/python -m pip install $PIP_INSTALL_ARGS -r /build/recording.txt \
    && /bin/sh /build/slim-venv.sh /opt/dcuav \
    && /opt/dcuav/bin/python -c "import numpy, zenoh, msgpack, rerun, matplotlib.backends.backend_agg"

FROM runtime AS recording
COPY --from=recording-deps /opt/dcuav /opt/dcuav
COPY --from=build /staging/ /opt/dcuav/
USER dcuav
WORKDIR /home/dcuav
ENTRYPOINT ["dcuav"]
CMD ["report", "/runs/case2"]
