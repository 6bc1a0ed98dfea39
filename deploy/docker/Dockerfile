# zforce in a container: `zforce` is the entry point, so `docker run IMAGE learner ...` runs a role.
#
#   docker build -f deploy/docker/Dockerfile -t zforce:cpu .                            # CPU (default)
#   docker build -f deploy/docker/Dockerfile --build-arg VARIANT=cuda -t zforce:cuda .  # CUDA torch
#
# Both start from the same Python image: the CUDA variant differs only in the torch wheel, which
# brings its CUDA libraries with it (the host needs the NVIDIA driver and container toolkit, and
# `actor.device` / `learner.device` = "cuda"). Build from the repository root (the context).
ARG PYTHON=3.11
FROM python:${PYTHON}-slim

# cpu | cuda; CUDA_WHEELS names the PyTorch wheel index of the CUDA build.
ARG VARIANT=cpu
ARG CUDA_WHEELS=cu128

# MuJoCo renders frames (env.obs = "pixels") without a display through EGL (GPU) or OSMesa (CPU).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/zforce
COPY pyproject.toml README.md ./
COPY common ./common
COPY actors ./actors
COPY learner ./learner
COPY planner ./planner
COPY deploy ./deploy
# The shipped expert policies (presets and README commands name experts/...).
COPY experts ./experts

# torch first, from the index of the variant, at the version pyproject.toml pins (one place).
RUN case "$VARIANT" in \
        cpu) index=https://download.pytorch.org/whl/cpu ;; \
        cuda) index="https://download.pytorch.org/whl/$CUDA_WHEELS" ;; \
        *) echo "VARIANT must be cpu or cuda, not '$VARIANT'" >&2; exit 1 ;; \
    esac \
    && torch=$(python -c "import tomllib; print(next(d for d in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if d.startswith('torch')))") \
    && pip install --no-cache-dir --index-url "$index" "$torch" \
    && pip install --no-cache-dir . \
    && zforce --help > /dev/null

ENV PYTHONUNBUFFERED=1 \
    MUJOCO_GL=osmesa \
    MPLCONFIGDIR=/tmp/matplotlib
# A fixed uid, so that a volume's owner can be set to match (Kubernetes: fsGroup 10001).
RUN useradd --uid 10001 --create-home zforce && mkdir -p /runs /certs && chown zforce /runs
USER 10001
VOLUME ["/runs"]
# The router's port (a role that only connects needs none).
EXPOSE 7447

ENTRYPOINT ["zforce"]
CMD ["--help"]
