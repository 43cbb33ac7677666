#!/bin/sh
# Run the service image: read-only root filesystem, state (pose cache, jobs) in the named volume
# lidartouch-state, the drives read-only at /data, a checkpoint read-only at /models.
#   DATA        folder of drives for pose jobs (default ../shared/data/kitti_raw beside the checkout)
#   CHECKPOINT  depth checkpoint (.pt) for /v1/depth (optional)
#   LIDARTOUCH_API_KEYS  comma-separated keys, passed through (empty: no keys)
#   PORT (8000), NAME (lidartouch), IMAGE (lidartouch:latest)
set -eu
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-lidartouch:latest}
NAME=${NAME:-lidartouch}
PORT=${PORT:-8000}
DATA=${DATA:-$(cd .. && pwd)/shared/data/kitti_raw}
ENGINE=${ENGINE:-$(command -v podman || command -v docker || true)}
[ -n "$ENGINE" ] || { echo "container/run.sh: install podman or docker" >&2; exit 1; }
[ -d "$DATA" ] || { echo "container/run.sh: DATA=$DATA is not a folder" >&2; exit 1; }
set -- --detach --name "$NAME" --read-only --tmpfs /tmp -p "$PORT:$PORT" \
    -v lidartouch-state:/var/lib/lidartouch -v "$DATA:/data:ro" \
    -e LIDARTOUCH_API_KEYS="${LIDARTOUCH_API_KEYS:-}" -e PORT="$PORT"
if [ -n "${CHECKPOINT:-}" ]; then
    [ -f "$CHECKPOINT" ] || { echo "container/run.sh: CHECKPOINT=$CHECKPOINT not found" >&2; exit 1; }
    set -- "$@" -v "$(cd "$(dirname "$CHECKPOINT")" && pwd)/$(basename "$CHECKPOINT"):/models/$(basename "$CHECKPOINT"):ro" \
        -e "LIDARTOUCH_CHECKPOINT=/models/$(basename "$CHECKPOINT")"
fi
"$ENGINE" run "$@" "$IMAGE" serve --host 0.0.0.0 --port "$PORT"
echo "started $NAME on port $PORT (logs: $(basename "$ENGINE") logs $NAME; stop: $(basename "$ENGINE") rm -f $NAME)"
