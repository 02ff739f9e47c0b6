# docker compose -f docker/compose.yaml up --build
# The service listens on 127.0.0.1:8000 of the host; measurements live in the named volume.
services:
  cairn:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: cairn:0.1.0
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      CAIRN_LOG_LEVEL: info
    volumes:
      - cairn-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped

volumes:
  cairn-data:
