# One image for the API and the CPU workers:
#   docker build -f docker/Dockerfile -t objects-can-move .
#   api:    ocm serve --host 0.0.0.0 --port 8000
#   worker: ocm worker --concurrency 2
FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    OCM_DATA_DIR=/data OMP_NUM_THREADS=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libgl1 libglib2.0-0 curl \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY service ./service
COPY worker ./worker
COPY openapi ./openapi
# CPU build of torch first (the default wheel on PyPI is the CUDA one, several GB)
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --index-url ${TORCH_INDEX} "torch>=2.2" \
 && pip install ".[service]"
RUN useradd --create-home --uid 10001 ocm && mkdir -p /data && chown ocm /data
USER ocm
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --retries=5 CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["ocm", "serve", "--host", "0.0.0.0", "--port", "8000"]

# GPU workers: the same code on a CUDA base with the CUDA build of torch (DGCNN descriptors).
#   docker build -f docker/Dockerfile --target gpu -t objects-can-move:gpu .
FROM nvidia/cuda:12.4.1-runtime-ubuntu22.04 AS gpu
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 OCM_DATA_DIR=/data
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3.11 python3.11-venv python3-pip libgomp1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/* && python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /app
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY service ./service
COPY worker ./worker
RUN pip install "torch>=2.2" && pip install ".[service]"
RUN useradd --create-home --uid 10001 ocm && mkdir -p /data && chown ocm /data
USER ocm
VOLUME ["/data"]
CMD ["ocm", "worker", "--concurrency", "1"]
