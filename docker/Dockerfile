# syntax=docker/dockerfile:1
# PCS-Net service image: runtime dependencies only (no torch, no Open3D unless asked for), the
# shipped models inside the installed package, the viewer page, a non-root user, /data for
# jobs. Build from the repository root:
#   docker build -f docker/Dockerfile -t pcsnet-service .
#   docker build -f docker/Dockerfile --build-arg EXTRAS=las,open3d -t pcsnet-service .

ARG PYTHON_IMAGE=python:3.11-slim
ARG NODE_IMAGE=node:20-slim
# extras of pyproject.toml installed beside the runtime dependencies (comma-separated): las
# for LAS/LAZ; open3d adds the bpa and poisson meshers and the ms baseline
ARG EXTRAS=las

# ---------------------------------------------------------------- viewer: three.js from npm
FROM ${NODE_IMAGE} AS viewer
WORKDIR /viewer
COPY viewer/package.json viewer/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY viewer/ ./

# ---------------------------------------------------------------- builder: compiles Co3Ne
FROM ${PYTHON_IMAGE} AS builder
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
RUN python -m venv /opt/venv
WORKDIR /src

# Runtime dependencies first (pyproject.toml's [project] list plus the EXTRAS; not the
# train/dev extras), so that a source change does not reinstall them.
ARG EXTRAS
COPY pyproject.toml ./
RUN EXTRAS="$EXTRAS" python -c "import os, tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; x = p['optional-dependencies']; print('\n'.join(p['dependencies'] + [r for e in os.environ.get('EXTRAS', 'las').split(',') if e for r in x[e]]))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt

# The package itself; setup.py builds pcsnet._co3ne against the static geogram library of
# the geogram wheel. A locally built copy of the extension must not leak in.
COPY . .
RUN find pcsnet -name '_co3ne*.so' -delete \
    && pip install --no-deps . \
    && cd / && python -c "import pcsnet._co3ne, service.main; from pcsnet.models import models_dir; assert (models_dir() / 'pcsnet-uniform.onnx').is_file()" \
    && ! pip show torch >/dev/null 2>&1

# ---------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime
ARG EXTRAS
# libgomp for onnxruntime and geogram; the shared libraries open3d loads at import only when
# the open3d extra is in
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && case ",$EXTRAS," in *,open3d,*) apt-get install -y --no-install-recommends \
        libgl1 libegl1 libx11-6 libusb-1.0-0 libudev1 ;; esac \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 --user-group pcsnet \
    && mkdir -p /data \
    && chown pcsnet:pcsnet /data

COPY --from=builder /opt/venv /opt/venv
COPY --from=viewer /viewer /app/viewer

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PCSNET_VIEWER_DIR=/app/viewer \
    PCSNET_DATA_DIR=/data

USER pcsnet
WORKDIR /app
EXPOSE 8000
VOLUME ["/data"]

# /healthz answers 200 only once the model is loaded; urlopen raises on 503
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

CMD ["pcsnet", "serve", "--host", "0.0.0.0", "--port", "8000"]
