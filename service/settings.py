"""Service settings, read once from ``PCSNET_*`` environment variables."""

from __future__ import annotations

import os
import re
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from pcsnet.runtime import DEFAULT_MODEL


class Settings(BaseSettings):
    """Every knob of the service. ``PCSNET_<NAME>`` sets ``<name>`` (e.g. ``PCSNET_MAX_QUEUE``)."""

    model_config = SettingsConfigDict(env_prefix="PCSNET_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    model_path: Path = DEFAULT_MODEL
    adaptive_model_path: Path | None = Field(
        None, description="model for mode=adaptive; default: pcsnet-adaptive.onnx beside model_path"
    )
    saliency_model_path: Path | None = Field(
        None,
        description="saliency network of mode=adaptive; default: pcsnet-saliency.onnx beside "
        "model_path",
    )
    data_dir: Path = Path("pcsnet-data")
    db_path: Path | None = Field(None, description="job database; default: DATA_DIR/jobs.sqlite3")
    max_upload_bytes: int = Field(256 * 2**20, ge=1)
    max_points: int = Field(2_000_000, ge=1, description="most points an input file may hold")
    workers: int = Field(2, ge=1, description="simplifications that run at the same time")
    max_queue: int = Field(16, ge=0, description="requests that may wait for a worker")
    job_ttl: float = Field(86400.0, gt=0, description="seconds a finished job is kept")
    cleanup_interval: float = Field(60.0, gt=0, description="seconds between sweeps")
    retry_after: int = Field(5, ge=1, description="Retry-After seconds when the queue is full")
    threads: int = Field(
        0, ge=0, description="onnxruntime intra-op threads per run (0: CPU cores / workers)"
    )
    header_timeout: float = Field(
        10.0, gt=0, description="seconds a client has to send a request's headers (408 after)"
    )
    max_connections: int = Field(
        512, ge=1, description="open connections at most; a new one beyond is answered 503"
    )
    ray_address: str | None = Field(
        None,
        description="Ray cluster that runs the simplifications (the ray extra); none: here",
    )
    api_key: SecretStr | None = None
    log_level: str = "info"

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: object) -> object:
        return None if value in ("", None) else value

    @field_validator("api_key")
    @classmethod
    def _key_a_client_can_send(cls, value: SecretStr | None) -> SecretStr | None:
        # a client sends it as "Authorization: Bearer <key>": a header carries ASCII, and the
        # server strips what follows "Bearer ", so a key with spaces or other characters
        # could never match (the key itself is never echoed)
        if value is not None and not re.fullmatch(r"[\x21-\x7e]+", value.get_secret_value()):
            raise ValueError(
                "must be printable ASCII without spaces (clients send it in an Authorization "
                "header; this key could never match)"
            )
        return value

    @property
    def database(self) -> Path:
        return self.db_path or self.data_dir / "jobs.sqlite3"

    @property
    def onnx_threads(self) -> int:
        """Threads per onnxruntime run: ``threads``, or the cores shared among the workers
        (more would oversubscribe the CPU when every worker runs at once)."""
        return self.threads or max(1, (os.cpu_count() or 1) // self.workers)

    @property
    def adaptive_model(self) -> Path:
        return self.adaptive_model_path or self.model_path.with_name("pcsnet-adaptive.onnx")

    @property
    def saliency_model(self) -> Path:
        return self.saliency_model_path or self.model_path.with_name("pcsnet-saliency.onnx")

    def adaptive_missing(self) -> str:
        """Why mode=adaptive cannot run ("" when its model is there). The service's adaptive
        mode takes ŝ from the geometry of the upload, so the saliency network is optional."""
        return "" if self.adaptive_model.is_file() else f"not installed: {self.adaptive_model.name}"
