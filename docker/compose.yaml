# docker compose -f docker/compose.yaml up --build
services:
  pcsnet:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: pcsnet-service:latest
    ports:
      - "127.0.0.1:8000:8000"  # loopback only; put a TLS proxy in front to expose it
    environment:
      PCSNET_WORKERS: "2"
      PCSNET_MAX_QUEUE: "16"
      PCSNET_MAX_UPLOAD_BYTES: "268435456"
      PCSNET_MAX_POINTS: "2000000"
      PCSNET_JOB_TTL: "86400"
      PCSNET_THREADS: "0"
      PCSNET_API_KEY: "${PCSNET_API_KEY:-}"  # empty: no key required
    volumes:
      - pcsnet-data:/data  # job database, inputs and results survive restarts
    restart: unless-stopped
    stop_grace_period: 30s  # running jobs go back to the queue on SIGTERM

volumes:
  pcsnet-data:
