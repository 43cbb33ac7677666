# syntax=docker/dockerfile:1
# lidartouch HTTP service: `lidartouch serve` on port 8000 as a non-root user.
#   CPU (default):  docker build -t lidartouch .
#   CUDA:           docker build -t lidartouch:cuda --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#                   docker run --gpus all -e LIDARTOUCH_DEVICE=cuda ...
# The PyTorch wheels carry their own CUDA runtime: the host needs only the NVIDIA driver and the
# NVIDIA container toolkit.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: a virtual environment with the package and its dependencies ----------------------------
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from the chosen index: a plain "torch" requirement would pull the large CUDA build.
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY geoservice ./geoservice
COPY learn ./learn
COPY api ./api
RUN pip install --no-cache-dir . && pip check

# --- runtime: the environment only, no build files, no root -----------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="lidartouch" \
      org.opencontainers.image.description="Classical-geometry poses, sparse depth and LiDARTouch depth over HTTP" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    LIDARTOUCH_DATA_ROOT=/data \
    LIDARTOUCH_POSE_CACHE=/var/lib/lidartouch/poses.sqlite
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/lidartouch --create-home lidartouch \
    && mkdir -p /data && chown lidartouch:lidartouch /data
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /var/lib/lidartouch
VOLUME ["/var/lib/lidartouch"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
ENTRYPOINT ["lidartouch"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
