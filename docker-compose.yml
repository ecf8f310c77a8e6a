# The cabi stack with Postgres and an S3-compatible object store (MinIO) as the artefact root:
# database, Prefect server, MinIO, one-shot steps (the bucket; work pool, deployments, zombie-run
# automation) and workers.
#
#   mkdir -p datasets                       # D4RL files for the workers (mounted read-only at /datasets)
#   docker compose up -d --build            # then open http://127.0.0.1:4200
#   docker compose run --rm deploy prefect deployment run cabi/smoke
#   docker compose up -d --scale worker=2   # more workers on this machine
#   docker compose down                     # volumes keep the database and the bucket
#
# Ports are published on ${CABI_PUBLISH_ADDRESS}, 127.0.0.1 by default (this machine only). For
# workers on other machines, publish on an address they reach (CABI_PUBLISH_ADDRESS=0.0.0.0 or a
# LAN address, and CABI_UI_API_URL=http://THAT_ADDRESS:4200/api for the dashboard). The server then
# refuses to start without CABI_API_AUTH_STRING=user:password (Prefect's basic authentication:
# every client and worker sends it) or with a default CABI_DB_PASSWORD or CABI_S3_SECRET_KEY. On
# each other machine, with the same checkout and the same CABI_API_AUTH_STRING:
#   CABI_SERVER_HOST=THAT_ADDRESS docker compose --profile remote up -d remote-worker
# The image tag of the server matches the Prefect pin in pyproject.toml (tests check it).

name: cabi

x-cabi-env: &cabi-env
  PREFECT_API_URL: http://server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"
  CABI_ROOT: s3://${CABI_BUCKET:-cabi}/artefacts
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${CABI_S3_ACCESS_KEY:-cabi}
  AWS_SECRET_ACCESS_KEY: ${CABI_S3_SECRET_KEY:-cabi-secret}
  AWS_DEFAULT_REGION: us-east-1
  CABI_DATASET_DIR: /datasets
  CABI_CHECKPOINT_DIR: /checkpoints
  OMP_NUM_THREADS: "1"
  PREFECT_API_AUTH_STRING: ${CABI_API_AUTH_STRING:-}

services:
  postgres:
    image: postgres:16.6-alpine
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: ${CABI_DB_PASSWORD:-prefect}
      POSTGRES_DB: prefect
    volumes:
      - db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  server:
    image: prefecthq/prefect:3.9.4-python3.11
    command:
      - sh
      - -c
      - |
        refuse() { echo "error: the stack would be reachable on $$CABI_PUBLISH_ADDRESS:4200: $$1" >&2; exit 1; }
        case "$$CABI_PUBLISH_ADDRESS" in
          127.*|localhost|::1|"") ;;
          *)
            case "$$CABI_API_AUTH_STRING" in ?*:*) ;; *) refuse "set CABI_API_AUTH_STRING=user:password" ;; esac
            case "$${CABI_API_AUTH_STRING#*:}" in prefect|password|admin|"") refuse "CABI_API_AUTH_STRING needs a password of your own" ;; esac
            case "$$CABI_DB_PASSWORD" in prefect|postgres|password|"") refuse "set CABI_DB_PASSWORD to a password of your own" ;; esac
            case "$$CABI_S3_SECRET_KEY" in cabi-secret|minioadmin|"") refuse "set CABI_S3_SECRET_KEY to a secret of your own" ;; esac ;;
        esac
        if [ -n "$$CABI_API_AUTH_STRING" ]; then export PREFECT_SERVER_API_AUTH_STRING="$$CABI_API_AUTH_STRING"; fi
        exec prefect server start --host 0.0.0.0 --port 4200
    environment:
      CABI_PUBLISH_ADDRESS: ${CABI_PUBLISH_ADDRESS:-127.0.0.1}
      CABI_API_AUTH_STRING: ${CABI_API_AUTH_STRING:-}
      CABI_DB_PASSWORD: ${CABI_DB_PASSWORD:-prefect}
      CABI_S3_SECRET_KEY: ${CABI_S3_SECRET_KEY:-cabi-secret}
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${CABI_DB_PASSWORD:-prefect}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: ${CABI_UI_API_URL:-http://127.0.0.1:4200/api}
    ports:
      - "${CABI_PUBLISH_ADDRESS:-127.0.0.1}:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${CABI_S3_ACCESS_KEY:-cabi}
      MINIO_ROOT_PASSWORD: ${CABI_S3_SECRET_KEY:-cabi-secret}
    volumes:
      - artefacts:/data
    ports:
      - "${CABI_PUBLISH_ADDRESS:-127.0.0.1}:9000:9000"
      - "127.0.0.1:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  bucket:
    build: .
    image: cabi:0.1.0
    command: ["python", "-m", "cabi_core.storage.objectstore", "ensure-bucket"]
    environment: *cabi-env
    depends_on:
      minio:
        condition: service_healthy
    restart: "no"

  deploy:
    build: .
    image: cabi:0.1.0
    command: ["python", "-m", "deployments.stack", "setup"]
    environment: *cabi-env
    depends_on:
      server:
        condition: service_healthy
    restart: "no"

  worker:
    build: .
    image: cabi:0.1.0
    command: ["python", "-m", "deployments.worker", "--pool", "cabi", "--limit", "3"]
    environment: *cabi-env
    volumes:
      - ${CABI_DATASETS:-./datasets}:/datasets:ro
      - checkpoints:/checkpoints
    depends_on:
      server:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
      deploy:
        condition: service_completed_successfully
    restart: unless-stopped

  # A worker on another machine: the server and the bucket of the machine at CABI_SERVER_HOST.
  remote-worker:
    profiles: ["remote"]
    build: .
    image: cabi:0.1.0
    command: ["python", "-m", "deployments.worker", "--pool", "cabi", "--limit", "3"]
    environment:
      <<: *cabi-env
      PREFECT_API_URL: http://${CABI_SERVER_HOST:-127.0.0.1}:4200/api
      AWS_ENDPOINT_URL: http://${CABI_SERVER_HOST:-127.0.0.1}:9000
    volumes:
      - ${CABI_DATASETS:-./datasets}:/datasets:ro
      - checkpoints:/checkpoints
    restart: unless-stopped

volumes:
  db:
  artefacts:
  checkpoints:
