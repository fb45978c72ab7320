# syntax=docker/dockerfile:1
# PCS-Net service image: runtime dependencies only (no torch), the shipped model from
# models/, a non-root user, /data for jobs. Build from the repository root:
#   docker build -f docker/Dockerfile -t pcsnet-service .

ARG PYTHON_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- builder: compiles Co3Ne
FROM ${PYTHON_IMAGE} AS builder
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
RUN python -m venv /opt/venv
WORKDIR /src

# Runtime dependencies first (from pyproject.toml's [project] list plus the las extra:
# laspy and its LAZ backend lazrs, for LAS/LAZ uploads; and the open3d extra where there is
# one, for the ball-pivoting fallback; not the train/dev extras), so that a source change
# does not reinstall them.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; x = p['optional-dependencies']; print('\n'.join(p['dependencies'] + x['las'] + x.get('open3d', [])))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt

# The package itself; setup.py builds pcsnet._co3ne against the static geogram library of
# the geogram wheel. A locally built copy of the extension must not leak in.
COPY . .
RUN find pcsnet -name '_co3ne*.so' -delete \
    && pip install --no-deps . \
    && cd / && python -c "import pcsnet._co3ne, service.main, laspy, lazrs" \
    && ! pip show torch >/dev/null 2>&1

# ---------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime
# shared libraries open3d (ball-pivoting fallback, some baselines) loads at import
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libgomp1 libgl1 libegl1 libx11-6 libusb-1.0-0 libudev1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 --user-group pcsnet \
    && mkdir -p /data \
    && chown pcsnet:pcsnet /data

COPY --from=builder /opt/venv /opt/venv
COPY models/ /app/models/

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PCSNET_MODEL_PATH=/app/models/pcsnet-uniform.onnx \
    PCSNET_DATA_DIR=/data

USER pcsnet
WORKDIR /app
EXPOSE 8000
VOLUME ["/data"]

# /healthz answers 200 only once the model is loaded; urlopen raises on 503
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

CMD ["pcsnet", "serve", "--host", "0.0.0.0", "--port", "8000"]
