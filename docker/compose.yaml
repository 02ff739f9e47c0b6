# docker compose -f docker/compose.yaml up --build
# The service listens on 127.0.0.1:8000 of the host; measurements live in the named volume.
# API keys: export CAIRN_API_KEYS="key1,key2" (each at least 16 characters, e.g. `openssl rand -hex 24`)
# before `up`; unset, the service runs in open mode (no authentication), for local use only.
services:
  cairn:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: cairn:0.1.0
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      CAIRN_API_KEYS: ${CAIRN_API_KEYS:-}
      CAIRN_LOG_LEVEL: info
      CAIRN_LOG_FORMAT: json
      CAIRN_MAX_SESSIONS_PER_KEY: "100"
    volumes:
      - cairn-data:/data
    # Nothing but /data is written: the image's filesystem stays read-only
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
    # Time for in-flight requests after SIGTERM; a kill after it is still safe (acknowledged batches are on disk)
    stop_grace_period: 30s
    restart: unless-stopped
    deploy:
      resources:
        limits:
          memory: 4g

volumes:
  cairn-data:
