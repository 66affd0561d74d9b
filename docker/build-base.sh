#!/bin/sh
# The base image without a registry: Debian bookworm (minbase) with python3 (3.11) and its venv
# module, made by debootstrap and imported into the engine as IMAGE (default
# dcuav-base:bookworm). Nothing is done if the engine has IMAGE already (delete it with
# `docker rmi` to make it again). Needs root (debootstrap), or sudo; installs debootstrap with
# apt-get if it is missing.
#
#   docker/build-base.sh [IMAGE]
#
# The image is a plain root file system (no CMD, no ENV): the Dockerfile sets what it needs.
# Only bookworm's main suite is used (no bookworm-security): the image is for these tests and
# for machines without a registry; with one, the Dockerfile's default base (python:3.11-slim)
# is the one to use.
set -eu
IMAGE=${1:-dcuav-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
SUITE=bookworm

if docker image inspect "$IMAGE" >/dev/null 2>&1; then
    echo "build-base: $IMAGE is in the engine already"
    exit 0
fi
SUDO=
if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
if ! command -v debootstrap >/dev/null 2>&1; then
    echo "build-base: installing debootstrap (apt-get)"
    # A fresh machine may have no package lists yet: read them, then install.
    $SUDO apt-get install -y --no-install-recommends debootstrap >/dev/null 2>&1 || {
        $SUDO apt-get update -qq >/dev/null
        $SUDO apt-get install -y --no-install-recommends debootstrap >/dev/null
    }
fi
ROOTFS=$(mktemp -d "${TMPDIR:-/tmp}/dcuav-rootfs.XXXXXX")
trap '$SUDO rm -rf "$ROOTFS"' EXIT INT TERM
start=$(date +%s)
echo "build-base: debootstrap --variant=minbase $SUITE into $ROOTFS ($MIRROR)"
$SUDO debootstrap --variant=minbase --include=python3,python3-venv "$SUITE" "$ROOTFS" "$MIRROR" \
    >"$ROOTFS.log" 2>&1 || { tail -20 "$ROOTFS.log"; exit 1; }
rm -f "$ROOTFS.log"
# What a container never needs: package lists and archives, documentation, man pages, locales.
$SUDO chroot "$ROOTFS" apt-get clean
$SUDO rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/* "$ROOTFS"/var/log/* \
    "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* \
    "$ROOTFS"/usr/share/locale/* "$ROOTFS"/tmp/* "$ROOTFS"/root/.cache
$SUDO tar -C "$ROOTFS" --numeric-owner -c . | docker import \
    --message "debootstrap --variant=minbase --include=python3,python3-venv $SUITE" - "$IMAGE" >/dev/null
echo "build-base: $IMAGE imported in $(( $(date +%s) - start )) s," \
    "$(docker image inspect --format '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}')"
