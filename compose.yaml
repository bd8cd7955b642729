# microclear on PostgreSQL: the schema migrated once, two API processes, two solver workers.
#   MICROCLEAR_ADMIN_TOKEN=change-me docker compose up --build
# The API answers on http://127.0.0.1:8001 and http://127.0.0.1:8002 (the same service: put a
# proxy in front to balance them; it health-checks GET /readyz). Jobs run in the workers only.
# Every variable set here is a setting of service/config.py (MICROCLEAR_ + its name).

x-microclear: &microclear
  build: .
  image: microclear
  environment:
    MICROCLEAR_DATABASE_URL: postgresql+psycopg://microclear:microclear@db:5432/microclear
    MICROCLEAR_ADMIN_TOKEN: ${MICROCLEAR_ADMIN_TOKEN:?set MICROCLEAR_ADMIN_TOKEN (one token for every process)}
  depends_on:
    migrate:
      condition: service_completed_successfully
  restart: unless-stopped

x-worker: &worker
  <<: *microclear
  command: ["microclear", "worker", "--threads", "2"]
  healthcheck:
    disable: true # no HTTP here: the image's check (GET /readyz) is for the API processes

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: microclear
      POSTGRES_PASSWORD: microclear
      POSTGRES_DB: microclear
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U microclear -d microclear"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  # one-shot: apply the migrations, then exit; everything else starts after it succeeded
  migrate:
    build: .
    image: microclear
    command: ["microclear", "db", "upgrade"]
    environment:
      MICROCLEAR_DATABASE_URL: postgresql+psycopg://microclear:microclear@db:5432/microclear
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: "no"

  api-1:
    <<: *microclear
    command: ["microclear", "serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8001:8000"

  api-2:
    <<: *microclear
    command: ["microclear", "serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8002:8000"

  worker-1:
    <<: *worker

  worker-2:
    <<: *worker

volumes:
  pgdata:
