# The fedvru image: one `fedvru` entry point for the server, the vehicles and the dev PKI.
#
# Build from the repository root (the context must hold the sources):
#   docker build -f deploy/Dockerfile -t fedvru:dev .
#
# Build arguments:
#   BASE_IMAGE   anything with python3.11 and its venv module (the stdlib `ensurepip`):
#                python:3.11-slim-bookworm (default, pulled), or fedvru-base:bookworm built
#                locally by deploy/build-base-image.sh where no registry is reachable.
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL
#                package sources; the extra index defaults to PyTorch's CPU wheels, so that
#                torch==2.13.0 resolves to its CPU build (+cpu outranks the CUDA build on PyPI).
#   WHEELS_DIR   folder of wheels inside the build context, searched before the indexes
#                (default deploy/wheels, empty). deploy/ci-docker.sh fills build/docker-wheels.
#   OFFLINE      1: install from WHEELS_DIR only (air-gapped builds; no index is contacted).
#   CA_DIR       folder inside the build context whose *.pem / *.crt certificates pip trusts in
#                addition to its own bundle, for TLS-intercepting proxies (default deploy/ca).
#
# Works with the classic builder and BuildKit alike (no RUN --mount), so Compose v1 builds it.

ARG BASE_IMAGE=python:3.11-slim-bookworm

# -- deps stage: a virtual environment with fedvru's dependencies ----------------------------------
FROM ${BASE_IMAGE} AS deps
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG WHEELS_DIR=deploy/wheels
ARG OFFLINE=0
ARG CA_DIR=deploy/ca
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_FIND_LINKS=/tmp/wheels PIP_ROOT_USER_ACTION=ignore
COPY ${CA_DIR}/ /tmp/ca/
COPY ${WHEELS_DIR}/ /tmp/wheels/
COPY deploy/pip.sh /tmp/pip.sh
RUN python3.11 -m venv /opt/fedvru
# From pyproject.toml alone: this stage (torch, the slow part) stays cached until the dependency
# list changes, whatever happens to the sources.
COPY pyproject.toml /src/pyproject.toml
RUN python3.11 -c 'import tomllib; print("\n".join(tomllib.load(open("/src/pyproject.toml", "rb"))["project"]["dependencies"]))' \
      > /tmp/requirements.txt \
 && /tmp/pip.sh install --requirement /tmp/requirements.txt

# -- package stage: fedvru itself as a wheel ------------------------------------------------------
FROM deps AS package
COPY README.md /src/README.md
COPY proto /src/proto
COPY common /src/common
COPY server /src/server
COPY client /src/client
COPY perception /src/perception
RUN /tmp/pip.sh wheel --no-deps --wheel-dir /dist /src

# -- runtime stage: the environment, an unprivileged user, nothing of the build --------------------
FROM ${BASE_IMAGE}
ARG UID=10001
# /var/lib/fedvru holds the mount points compose and Kubernetes use; Docker copies their
# ownership into a fresh named volume, so the unprivileged user can write its state there.
RUN useradd --uid "${UID}" --user-group --home-dir /var/lib/fedvru --create-home --shell /usr/sbin/nologin fedvru \
 && install -d -o fedvru -g fedvru /var/lib/fedvru/state /var/lib/fedvru/pki /var/lib/fedvru/fleet
# The dependencies (a cached layer of 1 GB) and fedvru (a small one, the only layer a source
# change rebuilds) are copied separately.
COPY --from=deps /opt/fedvru /opt/fedvru
COPY --from=package /dist/ /tmp/dist/
RUN PIP_DISABLE_PIP_VERSION_CHECK=1 /opt/fedvru/bin/python -m pip install --no-deps --no-index --no-cache-dir /tmp/dist/*.whl \
 && rm -rf /tmp/dist
COPY deploy/healthcheck.py deploy/vehicle-slot.sh /opt/fedvru/deploy/
ENV PATH=/opt/fedvru/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    FEDVRU_LISTEN_ADDRESS=0.0.0.0:50051 \
    FEDVRU_METRICS_ADDRESS=0.0.0.0 \
    FEDVRU_METRICS_PORT=9100 \
    FEDVRU_STATE_DIR=/var/lib/fedvru/state
USER fedvru
WORKDIR /var/lib/fedvru
EXPOSE 50051 9100
# Asks the standard gRPC health service (grpc.health.v1), over TLS when the server has it. Only
# the server answers; vehicle containers switch the check off (compose: healthcheck.disable).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "/opt/fedvru/deploy/healthcheck.py"]
ENTRYPOINT ["fedvru"]
CMD ["--help"]
