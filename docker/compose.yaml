# docker compose -f docker/compose.yaml up          → the labeling service on :8000
# docker compose -f docker/compose.yaml run trainer selfsup3d demo   (profile "train")
name: selfsup3d

services:
  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile.service
    image: selfsup3d-service
    ports:
      - "8000:8000"
    environment:
      SELFSUP3D_API_KEYS: "${SELFSUP3D_API_KEYS:?set SELFSUP3D_API_KEYS='key:tenant,...'}"
      SELFSUP3D_LOG_LEVEL: "${SELFSUP3D_LOG_LEVEL:-info}"
    volumes:
      - data:/data
    restart: unless-stopped

  trainer:
    profiles: ["train"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.trainer
    image: selfsup3d-trainer
    environment:
      SELFSUP3D_SERVER: "http://service:8000"
      SELFSUP3D_API_KEY: "${SELFSUP3D_API_KEY:-}"
    volumes:
      - ../runs:/work/runs
    depends_on:
      - service

volumes:
  data:
