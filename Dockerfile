# syntax=docker/dockerfile:1
# lidartouch HTTP service: `lidartouch serve` on port 8000 as a non-root user (uid 10001).
#   CPU (default):  make image            (podman or docker build -t lidartouch:latest .)
#   No registry:    container/make-base.sh && make image BASE=localhost/lidartouch-python:bookworm
#   CUDA:           docker build -t lidartouch:cuda --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#                   docker run --gpus all -e LIDARTOUCH_DEVICE=cuda ...
# Build arguments for hosts whose pip needs a local CA bundle or a local torch wheel (make image passes
# them when the host has them): PIP_CERT (a CA bundle mounted into the build with --volume) and
# TORCH_FIND_LINKS (a mounted folder holding the torch==${TORCH_VERSION}+cpu wheel).
# The PyTorch wheels carry their own CUDA runtime: the host needs only the NVIDIA driver and the
# NVIDIA container toolkit.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: a virtual environment with the package and its dependencies ----------------------------
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
ARG PIP_CERT=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
SHELL ["/bin/sh", "-eu", "-c"]
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, the CPU build: a plain "torch" requirement would pull the large CUDA build.
RUN [ -n "$PIP_CERT" ] || unset PIP_CERT; \
    if [ -n "$TORCH_FIND_LINKS" ]; then \
        pip install --no-cache-dir --find-links "$TORCH_FIND_LINKS" "torch==${TORCH_VERSION}+cpu"; \
    else \
        pip install --no-cache-dir --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"; \
    fi
WORKDIR /src
COPY pyproject.toml README.md ./
COPY geoservice ./geoservice
COPY learn ./learn
COPY api ./api
# Not needed to run: the C++ headers, test binaries and test suite of torch, ONNX Runtime's
# model-conversion tools, TensorBoard's web-UI data server (the trainer only writes event files), the test
# suites of the other packages (sympy, numpy, matplotlib, ...).
RUN [ -n "$PIP_CERT" ] || unset PIP_CERT; \
    pip install --no-cache-dir . && pip check; \
    site=$(python3 -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
    rm -rf "$site/torch/include" "$site/torch/test" "$site/onnxruntime/transformers" \
        "$site/onnxruntime/quantization" "$site/onnxruntime/tools" "$site/tensorboard_data_server"; \
    find "$site" -depth -type d -name tests -not -path "$site/torch/*" -exec rm -rf {} +; \
    find "$site/torch/bin" -type f ! -name torch_shm_manager -delete; \
    pip uninstall -y -q pip setuptools 2>/dev/null || true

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
# PORT: the port `serve` listens on when it is not 8000 (container/run.sh sets both).
ENV PORT=8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen(f\"http://127.0.0.1:{os.environ['PORT']}/healthz\", timeout=4)"]
ENTRYPOINT ["lidartouch"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
