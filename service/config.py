"""Service settings: one pydantic-settings class, read from ``SELFSUP3D_*`` environment variables.

Every field is documented in ``service/README.md`` (the settings table). Validators fail fast at
start-up so a misconfigured service never starts half-working.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = [
    "DEFAULT_MAX_IMAGE_PIXELS",
    "DEFAULT_MODEL_PATH",
    "Settings",
    "parse_api_keys",
    "usable_cpus",
]

# The shipped default model (written by ``selfsup3d export``); may be absent in a fresh checkout.
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "assets" / "model.onnx"
# Pixels a frame may have by default: 4096×4096 (16.8 MP; 50 MB as BGR, the decode's peak
# about twice that). A fleet camera is 1–8 MP; 16384² (268 MP) let a 33 KB PNG cost 1.5 GB.
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def parse_api_keys(text: str) -> dict[str, str]:
    """Parses ``'key1:tenantA,key2:tenantB'`` into ``{key: tenant}``.

    Raises:
        ValueError: on an entry without ``:``, an empty key or tenant, or a repeated key. The
            message never contains a key.
    """
    keys: dict[str, str] = {}
    for position, entry in enumerate(e.strip() for e in text.split(",")):
        if not entry:
            continue
        key, sep, tenant = entry.rpartition(":")
        if not sep or not key.strip() or not tenant.strip():
            raise ValueError(f"api_keys: entry {position + 1} is not 'key:tenant'")
        if key.strip() in keys:
            raise ValueError(f"api_keys: entry {position + 1} repeats an earlier key")
        keys[key.strip()] = tenant.strip()
    return keys


class Settings(BaseSettings):
    """All the knobs of the labeling service (env prefix ``SELFSUP3D_``)."""

    model_config = SettingsConfigDict(env_prefix="SELFSUP3D_", extra="ignore")

    # Root of the embedded store: SQLite database, image/model blobs, uploaded drive logs.
    data_dir: Path = Path("selfsup3d-data")
    # ONNX model registered as version "builtin" and active for every tenant that has not
    # activated another one. None: the shipped service/assets/model.onnx if it exists.
    model_path: Path | None = None
    # Bearer API keys and their tenants, 'key1:tenantA,key2:tenantB'. Never logged.
    api_keys: SecretStr = SecretStr("")
    # Largest accepted request body for frames and other JSON/multipart requests, bytes (→ 413).
    max_body_bytes: int = Field(default=32 * 2**20, gt=0)
    # Largest accepted batch of frames (POST …/frames/batch), bytes (→ 413).
    max_batch_bytes: int = Field(default=64 * 2**20, gt=0)
    # Longest time a frame request's body may take to arrive once the request holds an
    # admission slot (its body is read only then), seconds (→ 408; the slot is freed).
    body_timeout_s: float = Field(default=60.0, gt=0)
    # Largest accepted drive-log archive upload, bytes (→ 413).
    max_archive_bytes: int = Field(default=8 * 2**30, gt=0)
    # Largest accepted ONNX model upload, bytes (→ 413).
    max_model_bytes: int = Field(default=512 * 2**20, gt=0)
    # Largest total size of the files extracted from one drive-log archive, bytes (zip bombs).
    max_extracted_bytes: int = Field(default=32 * 2**30, gt=0)
    # Most pixels (width × height) a session camera's frames may have: a larger camera is a
    # 422 at session creation (a drive log's, at upload). Each side is at most 16384 anyway.
    max_image_pixels: int = Field(default=DEFAULT_MAX_IMAGE_PIXELS, ge=1, le=16384 * 16384)
    # Concurrent onnxruntime runs in this process; further frames wait (the queue-depth gauge).
    inference_slots: int = Field(default=1, ge=1)
    # onnxruntime intra-op threads per run (0 = onnxruntime's default).
    intra_op_threads: int = Field(default=0, ge=0)
    # Background workers that process uploaded drive logs and re-runs.
    job_workers: int = Field(default=1, ge=1)
    # How long a replica's claim on a background job holds without renewal, seconds (renewed
    # every third of it): a replica that dies leaves its job to another after at most this.
    job_lease_s: float = Field(default=30.0, ge=1.0)
    # How often a replica polls the job queue for jobs queued through other replicas, seconds.
    job_poll_s: float = Field(default=1.0, gt=0)
    # Frames of a drive log after which its worker goes to another tenant's waiting job (the
    # log is queued again and resumes at its next frame).
    job_slice_frames: int = Field(default=50, ge=1)
    # Seconds a job runs on one claim: then a drive log yields as after a slice, and a re-run
    # (which starts again when resumed, so cannot yield) fails with an error saying so.
    job_budget_s: float = Field(default=3600.0, gt=0)
    # fsync blobs and SQLite commits (power-loss safe). false: safe against process crashes
    # (kill -9) only, faster on slow disks.
    fsync: bool = True
    # SQLite busy timeout: how long a writer waits for another writer's lock, seconds.
    db_timeout_s: float = Field(default=30.0, gt=0)
    # The store's database: unset → the SQLite file under data_dir; postgresql://… → PostgreSQL
    # (psycopg 3). Secret: it may hold a password.
    database_url: SecretStr | None = None
    # Where blob bytes (images, models) live: 'directory' (data_dir/blobs; a shared volume for
    # replicas) or 'postgres' (rows of the PostgreSQL database; needs database_url).
    blob_store: Literal["directory", "postgres"] = "directory"
    # Longest wait for a session's lock behind another request of the same session, seconds;
    # then 503 with Retry-After (no request waits on a session without limit).
    lock_timeout_s: float = Field(default=30.0, gt=0)
    # Admission control of heavy requests (frame POST/PUT, previews, maps, datasets), per
    # process: at most max_inflight run at once, at most max_queue wait for a slot; more are
    # refused at once with 503 + Retry-After. Defaults: the usable CPUs (at least 2), and 4
    # per usable CPU.
    max_inflight: int = Field(default_factory=lambda: max(2, usable_cpus()), ge=1, le=1024)
    max_queue: int = Field(default_factory=lambda: 4 * usable_cpus(), ge=0, le=100000)
    # Longest wait for an admission slot, seconds: a request that waited longer gets a 503
    # instead of doing stale work, and one that can expect to wait longer is refused at once.
    queue_timeout_s: float = Field(default=1.0, gt=0)
    # Bind address and port of `selfsup3d serve`.
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    # Log level of the service loggers (keys are never logged at any level).
    log_level: str = "info"

    @field_validator("api_keys")
    @classmethod
    def _check_keys(cls, value: SecretStr) -> SecretStr:
        parse_api_keys(value.get_secret_value())
        return value

    @field_validator("log_level")
    @classmethod
    def _check_level(cls, value: str) -> str:
        if value.lower() not in {"critical", "error", "warning", "info", "debug"}:
            raise ValueError(f"log_level: unknown level {value!r}")
        return value.lower()

    @cached_property
    def tenants_by_key(self) -> dict[str, str]:
        """``{api key: tenant}`` parsed from :attr:`api_keys`."""
        return parse_api_keys(self.api_keys.get_secret_value())

    def resolved_model_path(self) -> Path | None:
        """The configured model, else the shipped default if it exists, else None."""
        if self.model_path is not None:
            return self.model_path
        return DEFAULT_MODEL_PATH if DEFAULT_MODEL_PATH.exists() else None
