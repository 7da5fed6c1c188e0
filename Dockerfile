# attnplan planning service.
#   docker build --build-arg BASE_IMAGE=python:3.12-slim -t attnplan .
#   docker run -p 127.0.0.1:8000:8000 -e WEB_CONCURRENCY=2 attnplan
# Settings: every ATTNPLAN_* variable of service/settings.py (e.g. ATTNPLAN_API_TOKEN, ATTNPLAN_SOLVER_WORKERS).
ARG BASE_IMAGE=python:3.12-slim

# ---------------------------------------------------------------- build: the project in its own venv
FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# The dependencies first, from the lock alone (exact versions and hashes: scripts/lock writes them from
# pyproject.toml), so that a change of the code does not reinstall them.  No matplotlib: it is the "plot" extra.
COPY requirements/ /src/requirements/
RUN pip install --require-hashes -r requirements/build.txt \
    && pip install --require-hashes -r requirements/runtime.txt
COPY . /src
# The package itself without dependencies (they are all installed above) and with the locked build tools.
RUN pip install --no-deps --no-build-isolation . && rm -rf /src/build \
    && ! python3 -c "import matplotlib" 2>/dev/null

# ---------------------------------------------------------------- runtime: the venv only, non-root
FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    WEB_CONCURRENCY=1 \
    PORT=8000 \
    ATTNPLAN_DATA_DIR=/var/lib/attnplan
# Debian's MONA translates temporal task formulas to automata (solver/model/temporal.py).
RUN apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends mona \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 attnplan \
    && useradd --system --uid 10001 --gid attnplan --home-dir /var/lib/attnplan --shell /usr/sbin/nologin attnplan \
    && mkdir -p /var/lib/attnplan && chown attnplan:attnplan /var/lib/attnplan
COPY --from=build /opt/venv /opt/venv
WORKDIR /var/lib/attnplan
USER 10001:10001
VOLUME ["/var/lib/attnplan"]
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD python3 -c "import os, sys, urllib.request; \
r = urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('PORT', '8000'), timeout=2); \
sys.exit(0 if r.status == 200 else 1)"
# exec: uvicorn is PID 1 and stops cleanly on SIGTERM; WEB_CONCURRENCY server processes share the SQLite store.
CMD ["sh", "-c", "exec uvicorn service.main:app --host 0.0.0.0 --port \"$PORT\" --workers \"$WEB_CONCURRENCY\" --timeout-graceful-shutdown 10"]
