# The dcuav image: the GCU, UAV and logger services (`dcuav gcu|uav|record`), one per container
# (docker-compose.yml), or a whole run in one container (the default command).
#
#   docker build -t dcuav:0.1.0 .
#   docker run --rm -v "$PWD/runs:/runs" dcuav:0.1.0         # dcuav run case2 --out /runs/case2
#
# Installed from the project's own pyproject.toml: the runtime dependencies only (no test extra).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    NUMBA_CACHE_DIR=/var/cache/dcuav/numba

# The services run as this user; compose may run them under the host's uid to own ./runs.
RUN groupadd --gid 1000 dcuav \
    && useradd --uid 1000 --gid dcuav --create-home --shell /usr/sbin/nologin dcuav \
    && mkdir /runs \
    && chown dcuav:dcuav /runs

WORKDIR /src
COPY pyproject.toml README.md __init__.py ./
COPY common/ common/
COPY gcu/ gcu/
COPY uav/ uav/
COPY scenarios/ scenarios/
# The model and planner kernels (numba) are compiled here, once, into NUMBA_CACHE_DIR
# (site-packages is not writable at run time, and without a writable cache every process
# would compile them again, ~10 s each); the cache stays writable for any uid compose uses.
RUN pip install . \
    && cd / \
    && rm -rf /src \
    && python -m dcuav.uav.planner_kernel \
    && chmod -R a+rwX /var/cache/dcuav

USER dcuav
WORKDIR /home/dcuav
ENTRYPOINT ["dcuav"]
CMD ["run", "case2", "--out", "/runs/case2"]
