# The calidet service image: FastAPI + onnxruntime, the default bundle inside, no torch, non-root.
# numba caches its compiled kernels in /tmp/numba (the k8s pod's /tmp is a writable emptyDir).
# BASE: any Debian-like image with python 3.11, venv and useradd (scripts/build_image.sh --debian-base).
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    CALIDET_BUNDLE=/app/models/default CALIDET_STATE_DIR=/var/lib/calidet \
    NUMBA_CACHE_DIR=/tmp/numba
# uid / gid 10001: deploy/k8s runs the pod as that user (runAsNonRoot, runAsUser, fsGroup)
RUN groupadd --gid 10001 calidet && useradd --create-home --uid 10001 --gid 10001 calidet \
    && mkdir -p /var/lib/calidet && chown calidet /var/lib/calidet
WORKDIR /app

COPY pyproject.toml README.md Makefile ./
# every package of pyproject.toml's packages.find: the CLI registers all their subcommands
COPY calidet ./calidet
COPY detector ./detector
COPY calibrators ./calibrators
COPY evaluation ./evaluation
COPY reproduce ./reproduce
COPY service ./service
COPY training ./training
COPY models/default ./models/default
# the int8 serving option: point CALIDET_BUNDLE at /app/models/default-int8
COPY models/default-int8 ./models/default-int8
# the same install step as `make serve`: a virtual environment with the serve extra (no torch), plus
# psycopg for the PostgreSQL store that replicas share (CALIDET_STORE_URL)
RUN python -m venv .venv-serve && .venv-serve/bin/pip install --no-cache-dir -e '.[serve,postgres]' \
    && ! .venv-serve/bin/python -c "import torch" 2>/dev/null

USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD .venv-serve/bin/python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"
# set CALIDET_ADMIN_TOKEN to enable /v1/recalibrate and activation; without it they answer 403
CMD [".venv-serve/bin/calidet", "serve", "--host", "0.0.0.0", "--port", "8000"]
