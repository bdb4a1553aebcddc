"""Every setting of the service, read once from ``KEEPOUT_*`` environment variables."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from schemas import ScenarioLimits
from service.storage.engine import normalised_url, sqlite_url

_DEFAULT_LIMITS = ScenarioLimits()
# Keys nobody should deploy with; refusing them beats a service that only looks protected.
_REFUSED_API_KEYS = {"changeme", "changethis", "secret", "password", "keepout"}
_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="KEEPOUT_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("keepout-data")
    database_url: str | None = Field(None, description=(
        "The job store: unset, SQLite under data_dir; postgresql://user@host:port/db (psycopg 3) to share "
        "jobs between API processes and workers on other machines."))
    broker_url: str | None = Field(None, description=(
        "Unset: jobs run in this server's worker processes. amqp://… (RabbitMQ) or redis://…: jobs run as Celery "
        "tasks on `keepout worker` processes anywhere; the job store (KEEPOUT_DATABASE_URL) must then be shared."))
    heartbeat_s: float = Field(2.0, gt=0, description="A broker worker renews its run's lease this often.")
    lease_s: float = Field(15.0, gt=0, description=(
        "A running job whose worker has not renewed its lease for this long is re-queued (its worker vanished)."))
    republish_after_s: float = Field(120.0, gt=0, description=(
        "A job still queued this long after its message was published is published again (the message may be lost)."))
    experiment_helpers: int = Field(16, ge=0, le=256, description=(
        "An experiment's trials are shared with at most this many other workers (0: its own worker runs them all)."))
    batch_size: int = Field(1, ge=1, le=64, description=(
        "Broker backend: small-lane jobs sent per message (1: one each); a batch saves per-message overhead."))
    workers: int = Field(default_factory=lambda: max(1, os.cpu_count() or 1), ge=0, le=256,
                         description="Worker processes; 0 accepts jobs without running them (API-only tests).")
    api_key: SecretStr | None = Field(None, description="When set, every /v1 and /metrics request must carry it.")

    max_body_bytes: int = Field(1_000_000, ge=1024, description="Larger request bodies get 413.")
    body_timeout_s: float = Field(10.0, gt=0, description="A request body not received within this gets 408.")
    max_connections: int = Field(256, ge=1, description="Concurrent connections; beyond it new requests get 503.")
    allowed_hosts: list[str] | None = Field(None, description=(
        "Host headers accepted (DNS-rebinding guard); unset: the loopback names when bound to loopback, else any."))
    cors_origins: list[str] = Field(default_factory=list, description="Origins allowed cross-origin; none by default.")
    allow_anonymous: bool = Field(False, description="Allow a non-loopback bind without KEEPOUT_API_KEY.")
    max_steps: int = Field(_DEFAULT_LIMITS.max_steps, ge=1)
    max_robots: int = Field(_DEFAULT_LIMITS.max_robots, ge=1)
    max_robot_steps: int = Field(_DEFAULT_LIMITS.max_robot_steps, ge=1)

    retention_days: float | None = Field(None, gt=0, description="Finished jobs older than this are purged; None keeps them.")
    job_timeout_s: float = Field(900.0, gt=0, description=(
        "The longest any run may take; a run is stopped and failed after its own timeout, "
        "job_timeout_min_s + cost x job_timeout_ms_per_cost, capped by this: a hung solver."))
    job_timeout_min_s: float = Field(60.0, gt=0, description="The timeout of the cheapest jobs (before the cap).")
    job_timeout_ms_per_cost: float = Field(10.0, ge=0, description=(
        "Timeout added per unit of a job's cost estimate (robot-couple-steps); ~5x the slowest measured rate."))
    big_job_cost: int = Field(10_000, ge=1, description=(
        "Jobs whose cost estimate reaches this run in the big lane, which never holds every worker."))
    big_job_workers: int | None = Field(None, ge=1, description=(
        "How many big jobs may run at once; unset: all workers but one (with one worker, that one)."))
    max_active_jobs_per_client: int = Field(100, ge=0, description=(
        "Queued plus running jobs one client (API key, or address when anonymous) may have; beyond it 429. 0: no limit."))
    worker_max_jobs: int = Field(10_000, ge=0, description=(
        "A worker that has run this many jobs exits after its job and is replaced (0: never)."))
    worker_max_rss_mb: float = Field(2048.0, ge=0, description=(
        "A worker whose resident memory exceeds this after a job exits and is replaced (0: never)."))
    max_attempts: int = Field(2, ge=1, description="Runs of one job whose worker crashed before it is failed.")
    recordings: bool = Field(True, description="Serve a Rerun recording of every succeeded job (rendered on first download).")
    recording_timeout_s: float = Field(120.0, gt=0, description="Rendering one recording longer than this gives 503.")
    sqlite_synchronous: Literal["NORMAL", "FULL"] = Field(
        "FULL", description="FULL makes an accepted job survive power loss, not only a killed process."
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    shape_cache_mb: float = Field(1024.0, ge=16.0, description=(
        "Memory a worker may keep for per-shape solver set-ups (templates, PIQP, IPOPT), by estimate; "
        "least recently used shapes are dropped beyond it."))

    @field_validator("broker_url", mode="before")
    @classmethod
    def _empty_broker_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @field_validator("api_key")
    @classmethod
    def _refuse_default_keys(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None:
            key = value.get_secret_value()
            if key.lower() in _REFUSED_API_KEYS or len(key) < 8:
                raise ValueError("KEEPOUT_API_KEY must be at least 8 characters and not a well-known default")
        return value

    @field_validator("database_url")
    @classmethod
    def _supported_database(cls, value: str | None) -> str | None:
        if value in (None, ""):
            return None
        scheme = value.split("://", 1)[0] if "://" in value else ""
        if scheme not in ("sqlite", "postgresql", "postgres", "postgresql+psycopg"):
            raise ValueError("KEEPOUT_DATABASE_URL must be sqlite:///PATH or postgresql://USER@HOST:PORT/DATABASE")
        return normalised_url(value)

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, value: Path) -> Path:
        # Workers are separate processes: give them a path that does not depend on their cwd.
        return value.expanduser().resolve()

    @model_validator(mode="after")
    def _limits_consistent(self) -> Settings:
        if self.max_robot_steps < self.max_steps:
            raise ValueError(f"max_robot_steps ({self.max_robot_steps}) must be at least max_steps ({self.max_steps})")
        # The shape cache alone may fill shape_cache_mb: a lower ceiling would recycle workers after every job.
        if self.broker_url is not None and not self.shared_store:
            raise ValueError("KEEPOUT_BROKER_URL needs a job store the workers share: set KEEPOUT_DATABASE_URL=postgresql://…")
        if self.lease_s <= 2 * self.heartbeat_s:
            raise ValueError(f"lease_s ({self.lease_s:g}) must exceed twice heartbeat_s ({self.heartbeat_s:g})")
        if self.worker_max_rss_mb and self.worker_max_rss_mb <= self.shape_cache_mb:
            raise ValueError(f"worker_max_rss_mb ({self.worker_max_rss_mb:g}) must exceed shape_cache_mb "
                             f"({self.shape_cache_mb:g}), or be 0 to turn the ceiling off")
        return self

    @property
    def big_lane_workers(self) -> int:
        """Big jobs running at once: all workers but one keep a worker free for small jobs."""
        if self.big_job_workers is not None:
            return self.big_job_workers
        return max(1, self.workers - 1)

    def timeout_s(self, cost: int) -> float:
        """A run's timeout: grows with its cost estimate, capped by job_timeout_s."""
        return min(self.job_timeout_s, self.job_timeout_min_s + cost * self.job_timeout_ms_per_cost / 1e3)

    @property
    def loopback(self) -> bool:
        return self.host in _LOOPBACK_HOSTS or self.host.startswith("127.")

    @property
    def trusted_hosts(self) -> list[str]:
        if self.allowed_hosts is not None:
            return self.allowed_hosts
        return sorted(_LOOPBACK_HOSTS) if self.loopback else ["*"]

    @property
    def limits(self) -> ScenarioLimits:
        return ScenarioLimits(max_steps=self.max_steps, max_robots=self.max_robots, max_robot_steps=self.max_robot_steps)

    @property
    def store_url(self) -> str:
        """The job store's database: KEEPOUT_DATABASE_URL, else the embedded SQLite file under data_dir."""
        return self.database_url or sqlite_url(self.data_dir / "jobs.sqlite3")

    @property
    def shared_store(self) -> bool:
        """Whether the store is a server other machines may share (PostgreSQL), not a file of this one."""
        return not self.store_url.startswith("sqlite")

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"


@lru_cache
def get_settings() -> Settings:
    return Settings()
