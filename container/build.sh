#!/bin/sh
# Build the service image (lidartouch:latest) with podman or docker, whichever is installed.
#   BASE   the Python base image (default python:3.11-slim-bookworm; where no registry is reachable,
#          make one with container/make-base.sh and pass BASE=localhost/lidartouch-python:bookworm)
#   IMAGE  the tag (default lidartouch:latest)
# With podman, the host's CA bundle and its pip find-links folder (a local CPU torch wheel) are
# mounted into the build when the host has them, so pip inside trusts what pip outside trusts.
set -eu
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-lidartouch:latest}
BASE=${BASE:-python:3.11-slim-bookworm}
ENGINE=${ENGINE:-$(command -v podman || command -v docker || true)}
[ -n "$ENGINE" ] || { echo "container/build.sh: install podman or docker" >&2; exit 1; }
set -- --build-arg "PYTHON_IMAGE=$BASE" -t "$IMAGE"
case "$(basename "$ENGINE")" in
podman)
    set -- "$@" --format docker   # podman's own OCI format drops HEALTHCHECK
    CA=${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
    if [ -f "$CA" ]; then
        set -- "$@" --volume "$(dirname "$CA"):/host-ca:ro" --build-arg "PIP_CERT=/host-ca/$(basename "$CA")"
    fi
    LINKS=$(python3 -m pip config get global.find-links 2>/dev/null || true)
    if [ -n "$LINKS" ] && ls "$LINKS"/torch-*+cpu-*.whl >/dev/null 2>&1; then
        set -- "$@" --volume "$LINKS:/host-wheels:ro" --build-arg TORCH_FIND_LINKS=/host-wheels
    fi
    ;;
esac
start=$(date +%s)
"$ENGINE" build "$@" .
echo "built $IMAGE in $(( $(date +%s) - start )) s: $("$ENGINE" image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%.2f GB", $1 / 1e9}')"
