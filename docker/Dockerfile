# Cairn service image. Build from the repository root (the build context):
#   docker build -f docker/Dockerfile -t cairn .
#   docker run --rm -p 127.0.0.1:8000:8000 -v cairn-data:/data -e CAIRN_API_KEYS=... cairn
# Settings are CAIRN_* environment variables (README "Running in production").
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Unprivileged user owning the data directory
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin cairn \
    && mkdir -p /data \
    && chown cairn:cairn /data

# The distribution: metadata first, then the cairn package (tests and docs stay out);
# GTSAM, numpy and scipy come as manylinux wheels, so no compiler is needed
WORKDIR /src
COPY pyproject.toml README.md ./
COPY cairn/ cairn/
RUN pip install --no-cache-dir . \
    && rm -rf /src

USER 10001:10001
WORKDIR /data
ENV CAIRN_HOST=0.0.0.0 \
    CAIRN_PORT=8000 \
    CAIRN_DATA_DIR=/data \
    CAIRN_LOG_FORMAT=json

# The SQLite measurement log (the truth; the graph is rebuilt from it on start)
VOLUME ["/data"]
EXPOSE 8000

# slim has no curl: ask /healthz with the standard library (urlopen raises on a non-2xx reply);
# start-period covers GTSAM's import and the replay of stored sessions' logs
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# uvicorn stops on SIGTERM (docker stop): in-flight requests finish, workers stop, the store closes
STOPSIGNAL SIGTERM
CMD ["cairn", "serve"]
