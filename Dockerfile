# One image for every MAO-Pose service (CPU). The services run without PyTorch; give the image
# PyTorch too (for `maopose train`, ACTOR, or a 2D backbone of your own) with
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu
# and a CUDA variant with
#   --build-arg BASE=nvidia/cuda:12.4.1-runtime-ubuntu22.04 --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
# (see docs/DEPLOY.md); nothing else changes.
ARG BASE=python:3.11-slim
FROM ${BASE}
ARG TORCH_INDEX=""
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# a base without Python (CUDA's, a bare Debian): give it 3.11 in a venv
RUN if ! command -v python >/dev/null; then apt-get update \
        && apt-get install -y --no-install-recommends python3.11 python3.11-venv \
        && python3.11 -m venv /opt/venv && rm -rf /var/lib/apt/lists/*; fi
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /app
RUN if [ -n "${TORCH_INDEX}" ]; then python -m pip install --index-url ${TORCH_INDEX} torch==2.13.0; fi
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
# onnxruntime: the CNN backbone as --backend onnx=models/backbone-small.onnx, without PyTorch
RUN python -m pip install -e . "onnxruntime>=1.20"
# the shipped calibrations, pose samples and checkpoints: services find them next to the code
COPY data data
COPY models models
# every service serves its Prometheus metrics here
EXPOSE 9100
CMD ["maopose", "--help"]
