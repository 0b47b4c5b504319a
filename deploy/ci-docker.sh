#!/usr/bin/env bash
# Make this machine ready to build and run the fedvru image, idempotently:
#   1. a Docker engine answers (installs docker.io and starts dockerd in the background if not),
#      and Compose is present (v2 plugin or v1 docker-compose);
#   2. the local base image exists (deploy/build-base-image.sh: no registry is needed);
#   3. a wheel folder holds every dependency, so `docker build` needs no network at all.
# Each step is skipped when its result is already there, so a second run takes seconds.
#
# Exit status: 0 ready; 3 no Docker engine can run here (callers skip); anything else fails.
# Environment: BASE_IMAGE (default fedvru-base:bookworm), WHEELS_DIR (default
# build/docker-wheels, inside the repository so it is part of the build context), PYTHON
# (default .venv/bin/python, else python3.11), DOCKERD_LOG (default /tmp/fedvru-dockerd.log).
set -euo pipefail
cd "$(dirname "$0")/.."

base_image="${BASE_IMAGE:-fedvru-base:bookworm}"
wheels_dir="${WHEELS_DIR:-build/docker-wheels}"
dockerd_log="${DOCKERD_LOG:-/tmp/fedvru-dockerd.log}"
if [[ -z "${PYTHON:-}" ]]; then
    if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3.11; fi
fi

no_engine() {
    echo "no Docker engine can run here: $*" >&2
    exit 3
}

apt_install() {
    [[ "$(id -u)" == 0 ]] || no_engine "$1 is missing and installing it needs root"
    command -v apt-get >/dev/null || no_engine "$1 is missing and there is no apt-get"
    echo "installing $*"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

engine_answers() {
    docker info >/dev/null 2>&1
}

# -- 1. engine --------------------------------------------------------------------------------
if ! engine_answers; then
    command -v dockerd >/dev/null || apt_install docker.io
    [[ "$(id -u)" == 0 ]] || no_engine "dockerd is not running and starting it needs root"
    if [[ ! -S /var/run/docker.sock ]] || ! pgrep -x dockerd >/dev/null; then
        echo "starting dockerd (log: $dockerd_log)"
        nohup dockerd >"$dockerd_log" 2>&1 &
    fi
    for _ in $(seq 60); do
        engine_answers && break
        sleep 1
    done
    engine_answers || no_engine "dockerd did not answer within 60 s; last log lines: $(tail -n 5 "$dockerd_log" 2>/dev/null)"
fi
if ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null; then
    apt_install docker-compose
fi

# -- 2. base image ----------------------------------------------------------------------------
if ! docker image inspect "$base_image" >/dev/null 2>&1; then
    command -v debootstrap >/dev/null || apt_install debootstrap
    deploy/build-base-image.sh "$base_image"
fi

# -- 3. wheel folder --------------------------------------------------------------------------
# Rebuilt when pyproject.toml (the dependency list) is newer than the folder's stamp. The
# project's own wheel is removed: the image always builds fedvru from the source it copies.
stamp="$wheels_dir/.complete"
if [[ ! -f "$stamp" || pyproject.toml -nt "$stamp" ]]; then
    echo "collecting wheels into $wheels_dir"
    rm -rf "$wheels_dir"
    mkdir -p "$wheels_dir"
    "$PYTHON" -m pip wheel --quiet --quiet --wheel-dir "$wheels_dir" . "setuptools>=77"
    rm -f "$wheels_dir"/fedvru-*.whl
    touch "$stamp"
fi
echo "docker ready: engine $(docker version --format '{{.Server.Version}}'), base image $base_image, wheels in $wheels_dir"
echo "offline compose: FEDVRU_BASE_IMAGE=$base_image FEDVRU_WHEELS_DIR=$wheels_dir FEDVRU_OFFLINE=1 docker compose up"
