"""Server settings: one pydantic-settings root, read from ``CAIRN_*`` environment variables.

The limits are part of the API contract (a request over one is refused with a
4xx problem naming the limit), so they are documented here, in docs/configuration.md and in /docs.
What each protects:

- ``max_body_bytes``, ``body_timeout_s``: a huge or slow upload is refused (413 / 408)
  before it is parsed; the body is buffered only up to the limit. Parsing runs on a
  worker thread, but JSON decoding and the store's canonical encoding hold the GIL
  (about 40 ms per MiB on the development machine), so the limit also bounds how
  long one big batch can delay everyone else's requests.
- ``max_scans_per_batch``, ``max_beams_per_scan``, ``max_odometry_per_batch``: one
  batch's validation and processing cost.
- ``max_sessions_per_key``: memory and threads (each session holds a pipeline and a
  worker thread); 422 beyond, until a session is deleted. ``max_sessions``: the same
  for the whole service, every key together (503 beyond), so many keys cannot add up
  to more sessions than the host holds.
- ``max_pending_batches``: how far a session's worker may fall behind its robot;
  429 with Retry-After beyond, so a client that posts faster than its session is
  processed slows down instead of growing the backlog without bound. Only batches
  accepted since the service started count: replaying the stored log after a restart
  is not a backlog, and a batch already stored is acknowledged again before the check.
- ``limit_concurrency``: requests in flight at once (503 beyond); a connection counts
  only while a request of it is being answered. ``request_head_timeout_s``: a
  connection whose request head is not complete this long after it opened (or after
  the first byte of a later request) is closed, so silent sockets cannot pile up.
  ``max_connections``: sockets held at once; one more closes the one waiting longest
  for a request head. ``timeout_keep_alive_s``: how long an idle keep-alive connection
  is held between requests.
- ``render_concurrency``, ``flush_concurrency``: map renders (CPU) and flush waits
  (which park a thread up to ``flush_timeout_s``) run on thread pools of their own,
  so neither can take the threads that serve batch POSTs.
- ``compute_concurrency``: session workers computing at once; with many sessions
  busy, more would only add threads contending for the GIL with the request path.
- ``global_localize_concurrency``, ``max_global_localize_rays``: global localisation
  (``/localize`` without a pose) casts a map-scan for every hypothesis over the map;
  its estimated rays are bounded (422 beyond) and only this many run at once (503
  with Retry-After beyond), so it cannot take the CPU the batch POSTs need.
- ``max_store_bytes``: the store file's size (507 beyond, as when the disk is full);
  none: the disk's free space.
"""
from __future__ import annotations

import hashlib
from enum import Enum
from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1024 * 1024
MIN_API_KEY_CHARS = 16


class LogFormat(str, Enum):
    logfmt = "logfmt"   # key=value pairs, one line per event
    json = "json"       # one JSON object per line


def hash_api_key(key: str) -> str:
    """What the store keeps of a key: its SHA-256, hex. Keys are random tokens, so no salt is needed."""
    return hashlib.sha256(key.encode()).hexdigest()


class Settings(BaseSettings):
    """Everything the HTTP service can be told; defaults run on loopback with SQLite."""

    model_config = SettingsConfigDict(env_prefix="CAIRN_", extra="ignore")

    host: str = Field("127.0.0.1", description="interface to listen on")
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Field(Path("./cairn-data"), description="where the SQLite store lives")
    log_level: str = Field("info", description="uvicorn / logging level")
    log_format: LogFormat = Field(LogFormat.logfmt, description="logfmt (key=value) or json lines")

    # -- auth -----------------------------------------------------------------
    api_keys: SecretStr = Field(
        SecretStr(""),
        description="comma-separated API keys, each at least 16 characters, sent as `Authorization: Bearer "
                    "<key>`; empty: open mode (no authentication, for local use)")

    # -- limits (documented API contract) -----------------------------------
    max_body_bytes: int = Field(4 * MiB, gt=0, description="largest request body, bytes (413 beyond)")
    body_timeout_s: float = Field(60.0, gt=0, description="longest time to receive a request body, s (408 beyond)")
    max_scans_per_batch: int = Field(2000, gt=0, description="scans in one batch")
    max_beams_per_scan: int = Field(8192, gt=1, description="ranges in one scan")
    max_odometry_per_batch: int = Field(100_000, gt=0, description="odometry messages in one batch")
    flush_timeout_s: float = Field(300.0, gt=0, description="default and largest wait of POST .../flush, s")
    max_sessions_per_key: int = Field(100, gt=0, description="live sessions one API key may hold (422 beyond); "
                                                             "in open mode, sessions in all")
    max_sessions: int = Field(256, gt=0, description="live sessions in all, every key together (503 beyond)")
    max_pending_batches: int = Field(1000, gt=0, description="batches accepted since start-up and not yet processed, "
                                                             "per session (429 with Retry-After beyond)")
    limit_concurrency: int = Field(256, gt=0, description="requests in flight at once (503 beyond); idle "
                                                          "connections do not count")
    request_head_timeout_s: float = Field(5.0, gt=0, description="a connection's request head must be complete "
                                                                 "this long after it opened (or after the "
                                                                 "request's first byte), s; closed otherwise")
    max_connections: int = Field(1024, gt=0, description="open connections at once; one more closes the one "
                                                         "waiting longest for a request head")
    timeout_keep_alive_s: float = Field(5.0, gt=0, description="uvicorn: idle keep-alive connections closed after, s")
    render_concurrency: int = Field(2, gt=0, description="map renders at once (others wait their turn)")
    flush_concurrency: int = Field(64, gt=0, description="flush requests waiting at once (others wait their turn)")
    compute_concurrency: int = Field(1, gt=0, description="session workers applying batches at once, whatever the "
                                                          "number of sessions (others wait their turn)")
    global_localize_concurrency: int = Field(1, gt=0, description="global localisations (/localize without a "
                                                                  "pose) at once (503 with Retry-After beyond)")
    max_global_localize_rays: int = Field(30_000_000, gt=0, description="estimated map-scan rays of one global "
                                                                         "localisation (422 beyond)")
    max_store_bytes: int | None = Field(None, gt=0, description="largest store file, bytes (507 beyond); "
                                                                "none: the disk's free space")

    @field_validator("api_keys")
    @classmethod
    def _keys_are_long_enough(cls, value: SecretStr) -> SecretStr:
        short = [k for k in _split_keys(value.get_secret_value()) if len(k) < MIN_API_KEY_CHARS]
        if short:
            raise ValueError(f"{len(short)} API key(s) shorter than {MIN_API_KEY_CHARS} characters")
        return value

    @property
    def api_key_hashes(self) -> tuple[str, ...]:
        """SHA-256 (hex) of each configured key; empty in open mode."""
        return tuple(hash_api_key(k) for k in _split_keys(self.api_keys.get_secret_value()))

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_key_hashes)

    @property
    def store_path(self) -> Path:
        """The SQLite file holding every session's measurement log."""
        return self.data_dir / "cairn.sqlite3"


def _split_keys(text: str) -> list[str]:
    return [k.strip() for k in text.split(",") if k.strip()]


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, built once from the environment."""
    return Settings()
