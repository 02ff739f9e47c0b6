"""Run the service: ``serve()`` for the ``cairn serve`` command, ``main()`` for ``python -m cairn.server``."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from cairn.server.logs import configure_logging
from cairn.server.settings import Settings

log = logging.getLogger("cairn.server")


def serve(host: str | None = None, port: int | None = None, data_dir: str | Path | None = None,
          log_level: str | None = None) -> None:
    """Run uvicorn until interrupted. Arguments left None come from CAIRN_* variables or defaults."""
    import uvicorn

    from cairn.server.app import create_app

    given = {"host": host, "port": port, "data_dir": data_dir, "log_level": log_level}
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    configure_logging(settings.log_level, settings.log_format.value)
    log.info("starting", extra={"host": settings.host, "port": settings.port, "data_dir": str(settings.data_dir),
                                "auth": "api-keys" if settings.auth_enabled else "open",
                                "api_keys": len(settings.api_key_hashes)})
    uvicorn.Server(uvicorn_config(create_app(settings), settings)).run()


def uvicorn_config(app, settings: Settings):
    """uvicorn's configuration for the service: its h11 protocol with a request-head deadline and a connection
    cap (server.connections); the requests in flight are bounded by the app itself (server.concurrency)."""
    import uvicorn

    from cairn.server.connections import guarded_h11

    # Our middleware logs each request (with its id): uvicorn's access log would say it twice
    return uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                          log_config=None, access_log=False, ws="none", lifespan="on",
                          http=guarded_h11(settings.request_head_timeout_s, settings.max_connections),
                          timeout_keep_alive=settings.timeout_keep_alive_s, timeout_graceful_shutdown=10)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m cairn.server", description="Run the Cairn SLAM service.")
    parser.add_argument("--host", help="interface to listen on (default 127.0.0.1, or CAIRN_HOST)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000, or CAIRN_PORT)")
    parser.add_argument("--data-dir", help="directory of the SQLite store (default ./cairn-data, or CAIRN_DATA_DIR)")
    parser.add_argument("--log-level", help="debug | info | warning | error (default info)")
    args = parser.parse_args(argv)
    serve(args.host, args.port, args.data_dir, args.log_level)
