"""Server settings: one pydantic-settings root, read from ``CAIRN_*`` environment variables.

The limits are part of the API contract (a request over one is refused with a
4xx problem naming the limit), so they are documented here and in /docs.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1024 * 1024


class Settings(BaseSettings):
    """Everything the HTTP service can be told; defaults run on loopback with SQLite."""

    model_config = SettingsConfigDict(env_prefix="CAIRN_", extra="ignore")

    host: str = Field("127.0.0.1", description="interface to listen on")
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Field(Path("./cairn-data"), description="where the SQLite store lives")
    log_level: str = Field("info", description="uvicorn / logging level")

    # -- limits (documented API contract) -----------------------------------
    max_body_bytes: int = Field(16 * MiB, gt=0, description="largest request body, bytes (413 beyond)")
    max_scans_per_batch: int = Field(2000, gt=0, description="scans in one batch")
    max_beams_per_scan: int = Field(8192, gt=1, description="ranges in one scan")
    max_odometry_per_batch: int = Field(100_000, gt=0, description="odometry messages in one batch")
    flush_timeout_s: float = Field(300.0, gt=0, description="default and largest wait of POST .../flush, s")

    @property
    def store_path(self) -> Path:
        """The SQLite file holding every session's measurement log."""
        return self.data_dir / "cairn.sqlite3"


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, built once from the environment."""
    return Settings()
