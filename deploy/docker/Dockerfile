# zforce in a container: `zforce` is the entry point, so `docker run IMAGE learner ...` runs a role.
#
#   docker build -f deploy/docker/Dockerfile -t zforce:cpu .                            # CPU (default)
#   docker build -f deploy/docker/Dockerfile --build-arg VARIANT=cuda -t zforce:cuda .  # CUDA torch
#
# Both start from the same Python image: the CUDA variant differs only in the torch wheel, which
# brings its CUDA libraries with it (the host needs the NVIDIA driver and container toolkit, and
# `actor.device` / `learner.device` = "cuda"). Build from the repository root (the context).
#
# Offline or behind a mirror (a cluster without a route to the PyTorch index): put the torch
# wheel in deploy/docker/wheels/ and build with VARIANT=wheels; BASE names another image that
# has Python 3.11 and pip on its PATH (a registry mirror's, or one built locally). The other
# dependencies come from PyPI, or from the index that PIP_INDEX_URL names.
ARG PYTHON=3.11
ARG BASE=python:${PYTHON}-slim

# Stage 1: everything pip installs, in a venv, so that the final image holds no wheel files.
FROM ${BASE} AS build
# cpu | cuda | wheels; CUDA_WHEELS names the PyTorch wheel index of the CUDA build.
ARG VARIANT=cpu
ARG CUDA_WHEELS=cu128
# TORCH_INDEX: another index for torch (PyPI's torch for Linux x86_64 is a CUDA build:
# VARIANT=cuda TORCH_INDEX=https://pypi.org/simple builds without the PyTorch index).
ARG TORCH_INDEX=
ARG PIP_INDEX_URL=https://pypi.org/simple
WORKDIR /src
COPY pyproject.toml README.md ./
COPY common ./common
COPY actors ./actors
COPY learner ./learner
COPY planner ./planner
COPY deploy ./deploy
# torch first, from the variant's source, at the version pyproject.toml pins (one place).
RUN python -m venv /opt/venv \
    && . /opt/venv/bin/activate \
    && torch=$(python -c "import tomllib; print(next(d for d in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if d.startswith('torch')))") \
    && case "$VARIANT" in \
        cpu) pip install --no-cache-dir --index-url "${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}" "$torch" ;; \
        cuda) pip install --no-cache-dir --index-url "${TORCH_INDEX:-https://download.pytorch.org/whl/$CUDA_WHEELS}" "$torch" ;; \
        wheels) pip install --no-cache-dir --find-links deploy/docker/wheels --index-url "$PIP_INDEX_URL" "$torch" ;; \
        *) echo "VARIANT must be cpu, cuda or wheels, not '$VARIANT'" >&2; exit 1 ;; \
    esac \
    && pip install --no-cache-dir --index-url "$PIP_INDEX_URL" . \
    && zforce --help > /dev/null

# Stage 2: the runtime image.
FROM ${BASE}
# MuJoCo renders frames (env.obs = "pixels") without a display through EGL: the NVIDIA driver's
# where the container toolkit mounts it (NVIDIA_DRIVER_CAPABILITIES: graphics), else Mesa's
# software renderer. Not OSMesa: beside the CUDA build's triton it segfaults (two LLVMs).
# gcc: an MPC actor compiles the planner's loops (planner/kernels.c) for its node's CPU on first
# use (-march=native, so not at image build); without it the planner runs them as torch ops.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/venv /opt/venv
WORKDIR /opt/zforce
# The shipped expert policies (presets and README commands name experts/...).
COPY experts ./experts

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    MPLCONFIGDIR=/tmp/matplotlib
# A fixed uid, so that a volume's owner can be set to match (Kubernetes: fsGroup 10001).
RUN useradd --uid 10001 --create-home zforce && mkdir -p /runs /certs && chown zforce /runs \
    && zforce --help > /dev/null
USER 10001
VOLUME ["/runs"]
# The router's port (a role that only connects needs none).
EXPOSE 7447

ENTRYPOINT ["zforce"]
CMD ["--help"]
