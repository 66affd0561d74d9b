# The dcuav images, two targets of this file:
#   flight (dcuav-flight:0.1.0): the router, GCU and UAV services (`dcuav router|gcu|uav`);
#   full (dcuav:0.1.0, the last stage): the flight image plus what the logger (`dcuav record`),
#     `dcuav run` and `dcuav report` need (rerun-sdk, matplotlib): the logger service, or a
#     whole run in one container (the default command).
# docker-compose.yml builds both (one service each) and runs each service in the smaller one
# that has what it imports.
#
#   docker build -t dcuav:0.1.0 .                          # with a registry: python:3.11-slim
#   docker run --rm -v "$PWD/runs:/runs" dcuav:0.1.0         # dcuav run case2 --out /runs/case2
#
# Without a registry (`make compose`, docs/compose.md): the base is a Debian bookworm minbase
# made by debootstrap (docker/build-base.sh) and every dependency comes from a wheelhouse made
# on the host (docker/wheels/, `make wheels`), installed with pip's --no-index:
#
#   docker build --build-arg BASE_IMAGE=dcuav-base:bookworm \
#     --build-arg PIP_INSTALL_ARGS="--no-index --find-links /wheels" -t dcuav:0.1.0 .
#
# Installed from the project's own pyproject.toml, the runtime dependencies only (no test
# extra), into the virtual environment /opt/dcuav. The dependencies are installed before the
# sources are copied (a change of the code rebuilds only the small layers), in stages of their
# own, so that neither the wheelhouse nor the sources are in the images. Written for the
# classic builder too (Docker 20.10 without BuildKit): no RUN --mount, no heredocs. (A build
# argument is declared again in every stage that uses it: stages do not inherit them.)
ARG BASE_IMAGE=python:3.11-slim

# The flight dependencies, into the venv.
FROM ${BASE_IMAGE} AS flight-deps
ARG PIP_INSTALL_ARGS=""
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
# Empty but for a README unless `make wheels` filled it (then PIP_INSTALL_ARGS points pip here).
COPY docker/wheels/ /wheels/
COPY pyproject.toml docker/deps.py docker/slim-venv.sh docker/prune-target.sh /build/
RUN python3 -m venv /opt/dcuav \
    && python3 /build/deps.py flight /build/pyproject.toml > /build/flight.txt \
    && /opt/dcuav/bin/python -m pip install $PIP_INSTALL_ARGS -r /build/flight.txt \
    && /bin/sh /build/slim-venv.sh /opt/dcuav/lib/python3.11/site-packages
# The build stages' images (untagged, kept by the classic builder as its cache) carry this label:
# `docker image prune --filter label=org.dcuav.stage` removes them (`make compose-clean`).
LABEL org.dcuav.stage=build

# The recording dependencies, into /opt/dcuav-recording (on the venv's path in the full image),
# without what the venv has already.
FROM flight-deps AS recording-deps
ARG PIP_INSTALL_ARGS=""
RUN python3 /build/deps.py recording /build/pyproject.toml > /build/recording.txt \
    && /opt/dcuav/bin/python -m pip install $PIP_INSTALL_ARGS --target /opt/dcuav-recording \
        -r /build/recording.txt \
    && /bin/sh /build/prune-target.sh /opt/dcuav-recording /opt/dcuav \
    && /bin/sh /build/slim-venv.sh /opt/dcuav-recording

# The project's wheel, from its sources.
FROM flight-deps AS build
ARG PIP_INSTALL_ARGS=""
WORKDIR /src
COPY pyproject.toml README.md __init__.py ./
COPY common/ common/
COPY gcu/ gcu/
COPY uav/ uav/
COPY scenarios/ scenarios/
RUN /opt/dcuav/bin/python -m pip wheel --no-deps $PIP_INSTALL_ARGS --wheel-dir /dist .

FROM ${BASE_IMAGE} AS flight
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/dcuav/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    NUMBA_CACHE_DIR=/var/cache/dcuav/numba
# The services run as this user; compose runs them under the host's uid to own ./runs.
RUN groupadd --gid 1000 dcuav \
    && useradd --uid 1000 --gid dcuav --create-home --shell /usr/sbin/nologin dcuav \
    && mkdir /runs \
    && chown dcuav:dcuav /runs
COPY --from=flight-deps /opt/dcuav /opt/dcuav
COPY --from=build /dist/ /tmp/dist/
# The model and planner kernels (numba) are compiled here, once, into NUMBA_CACHE_DIR
# (site-packages is not writable at run time, and without a writable cache every process
# would compile them again, ~10 s each); the cache stays writable for any uid compose uses.
RUN pip install --no-deps --no-index /tmp/dist/*.whl \
    && rm -rf /tmp/dist \
    && python -m dcuav.uav.planner_kernel \
    && chmod -R a+rwX /var/cache/dcuav
# Healthy: a router listens on its endpoint, a GCU, UAV or logger holds a connection to its
# router (`dcuav health`, reading /proc; no bus traffic).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 CMD ["dcuav", "health"]
USER dcuav
WORKDIR /home/dcuav
ENTRYPOINT ["dcuav"]
CMD ["run", "case2", "--no-record", "--out", "/runs/case2"]

FROM flight AS full
COPY --from=recording-deps /opt/dcuav-recording /opt/dcuav-recording
COPY docker/dcuav-recording.pth /opt/dcuav/lib/python3.11/site-packages/
CMD ["run", "case2", "--out", "/runs/case2"]
