# A shared tracking stack for aegis: PostgreSQL, an MLflow tracking server on it (artifacts in a
# volume, served through the server) and optuna-dashboard on the same PostgreSQL.
#
#   cd infra && POSTGRES_PASSWORD=... docker compose up -d
#   export MLFLOW_TRACKING_URI=http://127.0.0.1:5000
#
# Ports are published on 127.0.0.1 only; see README.md to open them to a team.
name: aegis

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: aegis
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-aegis}
      POSTGRES_DB: mlflow
    volumes:
      - pgdata:/var/lib/postgresql/data
      # Runs on the first start only (empty data volume): creates the optuna database.
      - ./postgres/init.sql:/docker-entrypoint-initdb.d/init.sql:ro
    ports:
      - "127.0.0.1:5432:5432"
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U aegis -d mlflow"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  mlflow:
    build:
      context: .
      dockerfile: services.Dockerfile
    image: aegis-services:latest
    depends_on:
      postgres:
        condition: service_healthy
    command:
      - mlflow
      - server
      - --backend-store-uri
      - postgresql://aegis:${POSTGRES_PASSWORD:-aegis}@postgres:5432/mlflow
      # Clients upload and download artifacts through the server (mlflow-artifacts:/ URIs),
      # so no client needs access to the volume.
      - --serve-artifacts
      - --artifacts-destination
      - /mlartifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --workers
      - "2"
      # Host headers the server accepts: the published port and other containers of this stack.
      - --allowed-hosts
      - localhost:*,127.0.0.1:*,mlflow:*,mlflow
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "127.0.0.1:5000:5000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 30
      start_period: 30s
    restart: unless-stopped

  optuna-dashboard:
    build:  # the same image as mlflow's (built once, then cached)
      context: .
      dockerfile: services.Dockerfile
    image: aegis-services:latest
    depends_on:
      postgres:
        condition: service_healthy
    command:
      - optuna-dashboard
      - postgresql://aegis:${POSTGRES_PASSWORD:-aegis}@postgres:5432/optuna
      - --host
      - 0.0.0.0
      - --port
      - "8080"
    ports:
      - "127.0.0.1:8080:8080"
    restart: unless-stopped

  # Optional: aegis itself in a container (CPU), logging to the server above, e.g.
  #   docker compose --profile jobs run --rm aegis sweep sweeps/smoke.toml
  #   docker compose --profile jobs run --rm aegis table --experiment smoke --by alpha
  aegis:
    profiles: ["jobs"]
    build:
      context: ..
      dockerfile: Dockerfile
    depends_on:
      mlflow:
        condition: service_healthy
    environment:
      MLFLOW_TRACKING_URI: http://mlflow:5000
      AEGIS_DATA_DIR: /data
    working_dir: /work
    volumes:
      - ../sweeps:/work/sweeps:ro
      - runs:/work/runs
      - datasets:/data

volumes:
  pgdata:
  mlartifacts:
  runs:
  datasets:
