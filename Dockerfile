# microclear: the market-clearing service, installed from its wheel.
#   docker build -t microclear .
#   docker run -p 8000:8000 -v microclear-data:/data -e MICROCLEAR_ADMIN_TOKEN=change-me microclear
# On PostgreSQL with several API processes and workers: compose.yaml.

# stage 1: the wheels: microclear (the migrations and the demo scenario are package data inside
# it) and microclear-client (the API's models), which it requires at its exact version
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY client ./client
COPY solver ./solver
COPY service ./service
COPY migrations ./migrations
RUN pip wheel --no-deps --wheel-dir /dist . ./client

# stage 2: the service, installed from the wheel; no source tree in the image
FROM python:3.11-slim

# MPLCONFIGDIR: matplotlib (the plots) writes its cache there; the user's home is not writable.
# NUMBA_CACHE_DIR: the compiled kernels (the fast extra) are cached there, compiled once below
# and loaded when a worker starts (recompiled there, once, on a CPU unlike the build's)
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/var/cache/microclear/matplotlib \
    NUMBA_CACHE_DIR=/var/cache/microclear/numba \
    MICROCLEAR_DATABASE_URL=sqlite:////data/microclear.sqlite3

WORKDIR /app

# dependencies first, at the versions the repository pins (requirements/constraints.txt): this
# layer is rebuilt only when pyproject.toml or the pins change
COPY pyproject.toml README.md requirements/constraints.txt /tmp/deps/
COPY client/pyproject.toml client/README.md /tmp/deps/client/
RUN cd /tmp/deps \
    && mkdir -p solver service client/microclear_client \
    && touch solver/__init__.py service/__init__.py client/microclear_client/__init__.py \
    && pip install -c constraints.txt ./client '.[postgres,fast,pv]' \
    && pip uninstall -y microclear microclear-client \
    && rm -rf /tmp/deps

# then the wheels (microclear-client found beside microclear's) with the postgres, fast (numba) and pv (pvlib: the PV builder) extras; --no-index:
# every dependency comes from the layer above; the compiled kernels are compiled into NUMBA_CACHE_DIR here
COPY --from=build /dist /tmp/dist
RUN pip install --no-index --find-links /tmp/dist 'microclear[postgres,fast,pv]' \
    && rm -rf /tmp/dist \
    && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin microclear \
    && mkdir -p /data /var/cache/microclear/matplotlib /var/cache/microclear/numba \
    && python -c "import solver; assert solver.warm_kernels()" \
    && chown -R microclear /data /var/cache/microclear

USER microclear
VOLUME ["/data"]
EXPOSE 8000

# ready: the database answers and a worker's heartbeat is fresh (GET /readyz answers 200, else 503)
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]

CMD ["sh", "-c", "microclear db upgrade && exec microclear serve --host 0.0.0.0 --port 8000"]
