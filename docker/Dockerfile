# Cairn service image. Build from the repository root (the build context):
#   docker build -f docker/Dockerfile -t cairn .
#   docker run --rm -p 127.0.0.1:8000:8000 -v cairn-data:/data cairn
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Unprivileged user owning the data directory
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/cairn cairn \
    && mkdir -p /data \
    && chown cairn:cairn /data

# The distribution: metadata first, then the four packages (tests and docs stay out)
WORKDIR /src
COPY pyproject.toml README.md ./
COPY frontends/ frontends/
COPY graph/ graph/
COPY server/ server/
COPY clients/ clients/
RUN pip install --no-cache-dir . \
    && rm -rf /src/build /src/*.egg-info

USER 10001:10001
WORKDIR /home/cairn
ENV CAIRN_HOST=0.0.0.0 \
    CAIRN_PORT=8000 \
    CAIRN_DATA_DIR=/data

# The SQLite measurement log (the truth; the graph is rebuilt from it on start)
VOLUME ["/data"]
EXPOSE 8000

# slim has no curl: ask /healthz with the standard library (urlopen raises on a non-2xx reply)
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

CMD ["cairn", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
