# microclear: the market-clearing service on SQLite (a volume at /data).
#   docker build -t microclear .
#   docker run -p 8000:8000 -v microclear-data:/data -e MICROCLEAR_ADMIN_TOKEN=change-me microclear

# stage 1: the wheel (the migrations and the demo scenario are package data inside it)
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY service ./service
COPY migrations ./migrations
RUN pip wheel --no-deps --wheel-dir /dist .

# stage 2: the service, installed from the wheel; no source tree in the image
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MICROCLEAR_DATABASE_URL=sqlite:////data/microclear.sqlite3

WORKDIR /app

# dependencies first: this layer is rebuilt only when pyproject.toml changes
COPY pyproject.toml README.md /tmp/deps/
RUN cd /tmp/deps \
    && mkdir -p solver service \
    && touch solver/__init__.py service/__init__.py \
    && pip install '.[postgres]' \
    && pip uninstall -y microclear \
    && rm -rf /tmp/deps

# then the wheel with the postgres extra; --no-index: every dependency comes from the layer above
COPY --from=build /dist /tmp/dist
RUN pip install --no-index --find-links /tmp/dist 'microclear[postgres]' \
    && rm -rf /tmp/dist \
    && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin microclear \
    && mkdir -p /data \
    && chown microclear /data

USER microclear
VOLUME ["/data"]
EXPOSE 8000

CMD ["sh", "-c", "microclear db upgrade && exec microclear serve --host 0.0.0.0 --port 8000"]
