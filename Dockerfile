# The dcuav image: the router, GCU, UAV and logger services (`dcuav router|gcu|uav|record`), one
# per container (docker-compose.yml), or a whole run in one container (the default command).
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
# Installed from the project's own pyproject.toml: the runtime dependencies only (no test
# extra), into the virtual environment /opt/dcuav, built in a first stage so that neither the
# wheelhouse nor the sources are in the image. Written for the classic builder too (Docker
# 20.10 without BuildKit): no RUN --mount, no heredocs.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG PIP_INSTALL_ARGS=""
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
# Empty but for a README unless `make wheels` filled it (then PIP_INSTALL_ARGS points pip here).
COPY docker/wheels/ /wheels/
COPY pyproject.toml README.md __init__.py ./
COPY common/ common/
COPY gcu/ gcu/
COPY uav/ uav/
COPY scenarios/ scenarios/
COPY docker/slim-venv.sh /usr/local/bin/
# The Rerun viewer (rerun_cli, ~280 MB) is not needed in a container: recordings are opened on
# the host (docker/slim-venv.sh says what else goes).
RUN python3 -m venv /opt/dcuav \
    && /opt/dcuav/bin/python -m pip install $PIP_INSTALL_ARGS . \
    && /bin/sh /usr/local/bin/slim-venv.sh /opt/dcuav

FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/dcuav/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    NUMBA_CACHE_DIR=/var/cache/dcuav/numba

# The services run as this user; compose runs them under the host's uid to own ./runs.
RUN groupadd --gid 1000 dcuav \
    && useradd --uid 1000 --gid dcuav --create-home --shell /usr/sbin/nologin dcuav \
    && mkdir /runs \
    && chown dcuav:dcuav /runs
COPY --from=build /opt/dcuav /opt/dcuav
# The model and planner kernels (numba) are compiled here, once, into NUMBA_CACHE_DIR
# (site-packages is not writable at run time, and without a writable cache every process
# would compile them again, ~10 s each); the cache stays writable for any uid compose uses.
RUN python -m dcuav.uav.planner_kernel \
    && chmod -R a+rwX /var/cache/dcuav

# Healthy: a router listens on its endpoint, a GCU, UAV or logger holds a connection to its
# router (`dcuav health`, reading /proc; no bus traffic).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 CMD ["dcuav", "health"]
USER dcuav
WORKDIR /home/dcuav
ENTRYPOINT ["dcuav"]
CMD ["run", "case2", "--out", "/runs/case2"]
