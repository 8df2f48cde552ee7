# One image for every MAO-Pose service (CPU). A CUDA variant: build with
#   --build-arg BASE=nvidia/cuda:12.4.1-runtime-ubuntu22.04 --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
# (see docs/DEPLOY.md); nothing else changes.
ARG BASE=python:3.11-slim
FROM ${BASE}
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN command -v python >/dev/null || (apt-get update && apt-get install -y --no-install-recommends python3.11 python3-pip \
        && ln -s /usr/bin/python3.11 /usr/local/bin/python && rm -rf /var/lib/apt/lists/*)
WORKDIR /app
RUN python -m pip install --index-url ${TORCH_INDEX} torch==2.13.0
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
RUN python -m pip install -e .
# the shipped calibrations, pose samples and checkpoints: services find them next to the code
COPY data data
COPY models models
# every service serves its Prometheus metrics here
EXPOSE 9100
CMD ["maopose", "--help"]
