#!/bin/sh
# Make a Python base image locally, for hosts that reach no container registry: a minimal Debian
# bookworm (debootstrap) with Debian's python3 and python3-venv, imported into podman or docker as
# localhost/lidartouch-python:bookworm. Then: make image BASE=localhost/lidartouch-python:bookworm
# Needs root, debootstrap and a Debian mirror (MIRROR, default deb.debian.org).
set -eu
TAG=${TAG:-localhost/lidartouch-python:bookworm}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
ENGINE=${ENGINE:-$(command -v podman || command -v docker || true)}
[ -n "$ENGINE" ] || { echo "make-base.sh: neither podman nor docker is installed" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "make-base.sh: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 1; }
ROOT=$(mktemp -d /tmp/lidartouch-base.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$ROOT" "$MIRROR"
# An image needs no package lists, caches or logs; they are most of a minbase tree's churn.
chroot "$ROOT" apt-get clean
rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/var/cache/* "$ROOT"/var/log/* "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/*
tar -C "$ROOT" -c . | "$ENGINE" import --change 'CMD ["python3"]' - "$TAG"
echo "made $TAG"
