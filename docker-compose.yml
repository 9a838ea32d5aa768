# shimmylab with PostgreSQL: the database, the REST API (migrates, then serves) and a job worker.
#
#   docker compose up -d --build
#   docker compose logs api          # the first admin API key is printed once, on the API's first start
#   curl http://localhost:8000/health
#
# Configuration is by environment (every setting of service/settings.py: SHIMMYLAB_<NAME>). The commands below
# are exactly the ones tests/service/cli/test_serve.py runs against PostgreSQL (Docker does not run in CI):
#   api:    shimmylab db upgrade && shimmylab serve --no-bootstrap --host 0.0.0.0
#   worker: shimmylab worker
# With --no-bootstrap the database starts empty: upload runs (POST /api/v1/runs) and calibrate
# (POST /api/v1/calibrations), or load the bundled synthetic runs once:
#   docker compose exec api shimmylab ingest data/bench
# Scale workers with `docker compose up -d --scale worker=2`; a killed worker's job is retried by another.

x-shimmylab-env: &shimmylab-env
  SHIMMYLAB_DATABASE_URL: postgresql://shimmylab:${SHIMMYLAB_DB_PASSWORD:-shimmylab}@db:5432/shimmylab
  SHIMMYLAB_READ_REQUIRES_KEY: ${SHIMMYLAB_READ_REQUIRES_KEY:-false}
  SHIMMYLAB_RATE_LIMIT_PER_MINUTE: ${SHIMMYLAB_RATE_LIMIT_PER_MINUTE:-0}
  SHIMMYLAB_SCHEDULE_TICK_S: ${SHIMMYLAB_SCHEDULE_TICK_S:-15}
  SHIMMYLAB_WORKER_HEARTBEAT_S: ${SHIMMYLAB_WORKER_HEARTBEAT_S:-10}
  SHIMMYLAB_WORKER_STALLED_S: ${SHIMMYLAB_WORKER_STALLED_S:-30}

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: shimmylab
      POSTGRES_PASSWORD: ${SHIMMYLAB_DB_PASSWORD:-shimmylab}
      POSTGRES_DB: shimmylab
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U shimmylab -d shimmylab"]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 10s
    restart: unless-stopped

  api:
    build: .
    image: shimmylab:latest
    command: ["sh", "-c", "shimmylab db upgrade && shimmylab serve --no-bootstrap --host 0.0.0.0 --port 8000"]
    environment:
      <<: *shimmylab-env
    ports:
      - "${SHIMMYLAB_PORT:-8000}:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health').status != 200)"]
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 60s
    restart: unless-stopped

  worker:
    image: shimmylab:latest
    command: ["shimmylab", "worker"]
    environment:
      <<: *shimmylab-env
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_started
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata:
