#!/usr/bin/env bash
# Build the base image locally with debootstrap and `docker import`, for machines that cannot
# pull from any image registry. The image holds a minimal Debian bookworm with Python 3.11 and
# its venv module, which is all deploy/Dockerfile expects of BASE_IMAGE.
#
#   deploy/build-base-image.sh [TAG]      (default TAG: fedvru-base:bookworm)
#
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), FORCE=1 rebuilds an
# existing image. Needs root and debootstrap.
set -euo pipefail

tag="${1:-fedvru-base:bookworm}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"

if [[ "${FORCE:-0}" != 1 ]] && docker image inspect "$tag" >/dev/null 2>&1; then
    echo "base image $tag exists (FORCE=1 rebuilds it)"
    exit 0
fi
command -v debootstrap >/dev/null || { echo "debootstrap is not installed (apt-get install -y debootstrap)" >&2; exit 1; }

rootfs="$(mktemp -d "${TMPDIR:-/tmp}/fedvru-rootfs.XXXXXX")"
trap 'rm -rf "$rootfs"' EXIT

# python3.11-venv brings python3.11 and the pip/setuptools wheels ensurepip needs; debootstrap
# does not resolve its virtual dependency python3.11-distutils, so python3-distutils is named.
debootstrap --variant=minbase --include=python3.11-venv,python3-distutils bookworm "$rootfs" "$mirror"
# Trim what a container never uses: package caches and lists, docs, man pages, locales.
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*

tar --numeric-owner -C "$rootfs" -c . | docker import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["/bin/bash"]' \
    - "$tag"
echo "built base image $tag"
