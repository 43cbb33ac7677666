"""Service settings: environment variables prefixed ``LIDARTOUCH_`` (or a ``.env`` file), validated once
at start-up.

Every field ``name`` is read from ``LIDARTOUCH_<NAME>`` (``max_upload_mb`` from ``LIDARTOUCH_MAX_UPLOAD_MB``)
by pydantic-settings (:class:`EnvSettings`); an empty variable counts as unset. A wrong value stops the
start with one line naming the variable and what is wrong with it (:class:`SettingsError`); files and
folders are checked to exist. :class:`Settings` holds the same fields without reading the
environment, for a service started from code (the demo, the tests).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

PREFIX = "LIDARTOUCH_"
# LIDARTOUCH_ variables that other parts of the project read: not a typo of a service setting.
_OTHER_KNOWN = {"LIDARTOUCH_TEST_DATA"}

log = logging.getLogger("lidartouch.service")


class SettingsError(Exception):
    """A wrong setting: ``str(exc)`` is one line ``LIDARTOUCH_NAME: problem``."""


def env_name(field: str) -> str:
    return PREFIX + field.upper()


def _cpus() -> int:
    return max(1, os.cpu_count() or 1)


class Settings(BaseModel):
    """Configuration of one service instance (docs/service.md describes each variable)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    checkpoint: Path | None = Field(None, description="depth network checkpoint (.pt), or a .onnx from lidartouch "
                                                        "export (ONNX Runtime); unset: no /v1/depth")
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?|mps)$", description="torch device of the model")
    precision: Literal["auto", "fp32", "bf16", "fp16"] = Field(
        "auto", description="the depth network's arithmetic: auto = channels-last + bf16 autocast where the device "
                            "computes bf16 natively, else fp32")
    compile: bool = Field(False, description="run the depth network through torch.compile: faster per request, "
                                             "slower start-up (docs/benchmarks.md)")
    data_root: Path | None = Field(None, description="folder holding the drives that pose jobs may read")
    pose_cache: Path | None = Field(None, description="SQLite pose cache served by /v1/poses, written by jobs")
    jobs_db: Path | None = Field(None, description="SQLite job store (default: <pose_cache>.jobs.sqlite)")
    max_upload_mb: float = Field(32.0, gt=0, le=4096, description="largest request body, MiB")
    max_image_pixels: int = Field(16_777_216, ge=1, description="largest uploaded image, width x height")
    # NoDecode: the variable is a comma-separated list, not JSON.
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field((), description="comma-separated keys; empty: no "
                                                                             "authentication")
    compute_threads: int = Field(default_factory=_cpus, ge=1, le=256,
                                 description="requests of each geometry kind (pose, sparse depth, job submissions) "
                                             "computed at the same time")
    depth_concurrency: int = Field(2, ge=1, le=256,
                                   description="depth requests in compute at the same time (decoding and projection "
                                               "beside the model, which runs one at a time)")
    depth_queue: int = Field(6, ge=0, le=100_000, description="depth requests waiting beyond those in compute; "
                                                              "past it: 503 with Retry-After")
    pose_queue: int = Field(16, ge=0, le=100_000, description="pose requests (/v1/pose, /v1/poses, /v1/poses/batch) "
                                                              "waiting beyond those in compute")
    sparse_depth_queue: int = Field(16, ge=0, le=100_000, description="sparse-depth and model=classical depth "
                                                                      "requests waiting beyond those in compute")
    jobs_queue: int = Field(16, ge=0, le=100_000, description="pose-job submissions waiting beyond those in compute")
    request_deadline_s: float = Field(10.0, gt=0, le=3600,
                                      description="a request still queued this long after its arrival (or after "
                                                  "its X-Request-Timeout, when lower) is answered 503, uncomputed")
    job_workers: int = Field(default_factory=_cpus, ge=1, le=256, description="worker processes of a pose job")
    job_chunk_size: int = Field(8, ge=1, le=4096, description="target frames per unit of work of a pose job")
    job_max_interruptions: int = Field(3, ge=1, le=100,
                                       description="restarts a running job survives before it is marked failed")
    job_stale_s: float = Field(10.0, gt=0, le=3600,
                               description="a running job whose server is silent this long is resumed")
    pose_memory: int = Field(1024, ge=0, le=1_000_000, description="poses computed on a cache miss kept in memory")

    # --- field checks ------------------------------------------------------------------------------
    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if isinstance(v, str):
            v = [k.strip() for k in v.split(",") if k.strip()]
        keys = tuple(v)
        for k in keys:
            if any(c.isspace() for c in k) or not k.isprintable():
                raise ValueError("an API key holds white space or unprintable characters")
        return keys

    @field_validator("checkpoint")
    @classmethod
    def _checkpoint_file(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"{v}: checkpoint file not found")
        return v

    @field_validator("data_root")
    @classmethod
    def _data_folder(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_dir():
            raise ValueError(f"{v}: folder not found")
        return None if v is None else v.resolve()

    @field_validator("pose_cache", "jobs_db")
    @classmethod
    def _db_file(cls, v: Path | None) -> Path | None:
        if v is None:
            return v
        if v.exists() and not v.is_file():
            raise ValueError(f"{v}: not a file")
        if not v.parent.is_dir():
            raise ValueError(f"{v}: folder {v.parent} not found")
        return v

    @model_validator(mode="after")
    def _cache_readable(self) -> Settings:
        if self.pose_cache is not None and self.pose_cache.exists() and self.pose_cache.stat().st_size:
            from geoservice.errors import DataError
            from geoservice.poses.cache import PoseCache
            try:
                PoseCache(self.pose_cache).close()
            except DataError as exc:
                raise ValueError(f"pose_cache: {exc}") from None
        return self

    # --- derived -----------------------------------------------------------------------------------
    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def jobs_path(self) -> Path | None:
        """The job store: LIDARTOUCH_JOBS_DB, else beside the pose cache; None without a pose cache."""
        if self.jobs_db is not None:
            return self.jobs_db
        return None if self.pose_cache is None else self.pose_cache.with_name(self.pose_cache.name + ".jobs.sqlite")

    @property
    def jobs_enabled(self) -> bool:
        return self.data_root is not None and self.pose_cache is not None

    def public(self) -> dict:
        """The settings without secrets (for logs and ``serve --check``)."""
        d = self.model_dump(mode="json")
        d["api_keys"] = f"{len(self.api_keys)} configured"
        return d


def _one_line(exc: ValidationError) -> str:
    """``LIDARTOUCH_NAME: problem (got 'value')`` for every error, joined by "; "."""
    parts = []
    for err in exc.errors():
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        loc = err.get("loc", ())
        if loc:
            field, value = str(loc[0]), err.get("input")
            quoted = isinstance(value, str | int | float) and str(value) not in msg
            shown = f" (got {value!r})" if quoted else ""
        else:  # a model-level check names its field: "pose_cache: problem"
            field, _, msg = msg.partition(": ")
            shown = ""
        parts.append(" ".join(f"{env_name(field)}: {msg}{shown}".split()))
    return "; ".join(parts)


class EnvSettings(BaseSettings, Settings):
    """:class:`Settings` read from ``LIDARTOUCH_*`` environment variables and a ``.env`` file in the
    working folder (the environment wins)."""

    model_config = SettingsConfigDict(env_prefix=PREFIX, env_file=".env", env_ignore_empty=True, extra="ignore",
                                      frozen=True)


def load_settings() -> Settings:
    """Settings from the ``LIDARTOUCH_*`` variables of the process (and ``.env``); SettingsError in one
    line for a wrong value. Unknown ``LIDARTOUCH_*`` variables are logged, not fatal (a typo shows)."""
    known = {env_name(f) for f in Settings.model_fields} | _OTHER_KNOWN
    unknown = sorted(k for k in os.environ if k.startswith(PREFIX) and k not in known)
    if unknown:
        log.warning("ignoring unknown settings %s (known: %s)", ", ".join(unknown), ", ".join(sorted(known)))
    try:
        return EnvSettings()
    except ValidationError as exc:
        raise SettingsError(_one_line(exc)) from None
