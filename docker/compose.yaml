# docker compose -f docker/compose.yaml up          → PostgreSQL + two service replicas,
#                                                      on :8000 and :8001 (put a load balancer
#                                                      in front; any replica serves any session)
# docker compose -f docker/compose.yaml run trainer selfsup3d demo   (profile "train")
# Required: SELFSUP3D_API_KEYS='key:tenant,...' and SELFSUP3D_DB_PASSWORD.
name: selfsup3d

x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile.service
  image: selfsup3d-service
  environment:
    SELFSUP3D_API_KEYS: "${SELFSUP3D_API_KEYS:?set SELFSUP3D_API_KEYS='key:tenant,...'}"
    SELFSUP3D_DATABASE_URL: "postgresql://selfsup3d:${SELFSUP3D_DB_PASSWORD:?set SELFSUP3D_DB_PASSWORD}@db:5432/selfsup3d"
    SELFSUP3D_LOG_LEVEL: "${SELFSUP3D_LOG_LEVEL:-info}"
  volumes:
    - data:/data  # one blob store and one drive-log folder for every replica
  depends_on:
    db:
      condition: service_healthy
  restart: unless-stopped

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: selfsup3d
      POSTGRES_DB: selfsup3d
      POSTGRES_PASSWORD: "${SELFSUP3D_DB_PASSWORD:?set SELFSUP3D_DB_PASSWORD}"
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "selfsup3d", "-d", "selfsup3d"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  service-1:
    <<: *replica
    ports:
      - "8000:8000"

  service-2:
    <<: *replica
    ports:
      - "8001:8000"

  trainer:
    profiles: ["train"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.trainer
    image: selfsup3d-trainer
    environment:
      SELFSUP3D_SERVER: "http://service-1:8000"
      SELFSUP3D_API_KEY: "${SELFSUP3D_API_KEY:-}"
    volumes:
      - ../runs:/work/runs
    depends_on:
      - service-1

volumes:
  data:
  pgdata:
