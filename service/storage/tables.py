"""The job store's tables, as SQLAlchemy Core metadata: what the migrations build and the store queries.

Times are unix seconds (double precision): the store compares and orders them, and the API renders them.
``seq`` orders jobs (claims oldest first, pages newest first) and is the listing's cursor.
"""

from __future__ import annotations

import sqlalchemy as sa

metadata = sa.MetaData()

# SQLite's AUTOINCREMENT needs exactly INTEGER PRIMARY KEY; PostgreSQL gets a 64-bit identity.
_SEQ = sa.BigInteger().with_variant(sa.Integer(), "sqlite")

jobs = sa.Table(
    "jobs", metadata,
    sa.Column("seq", _SEQ, primary_key=True, autoincrement=True),
    sa.Column("id", sa.Text, nullable=False, unique=True),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("progress", sa.Float(53), nullable=False, server_default="0"),
    sa.Column("message", sa.Text, nullable=False, server_default=""),
    sa.Column("created_at", sa.Float(53), nullable=False),
    sa.Column("started_at", sa.Float(53)),
    sa.Column("finished_at", sa.Float(53)),
    sa.Column("request", sa.Text, nullable=False),
    sa.Column("options", sa.Text, nullable=False, server_default="{}"),
    sa.Column("result", sa.Text),
    sa.Column("problem", sa.Text),
    sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
    sa.Column("claim", sa.Text),
    sa.Column("cost", sa.BigInteger, nullable=False, server_default="0"),
    sa.Column("client", sa.Text),
    # What a person finds a job by (issue 12): a free name, tags (JSON list, shown; job_tags filters),
    # and the result's outcome once finished: solved | infeasible | failed.
    sa.Column("name", sa.Text),
    sa.Column("tags", sa.Text, nullable=False, server_default="[]"),
    sa.Column("outcome", sa.Text),
    # The broker backend: when the job's message was last published, and the running worker's last heartbeat.
    sa.Column("published_at", sa.Float(53)),
    sa.Column("heartbeat_at", sa.Float(53)),
    # An experiment job's artifact names (JSON list), written with its artifacts: its links list them.
    sa.Column("artifacts", sa.Text),
    sqlite_autoincrement=True,
)

idempotency = sa.Table(
    "idempotency", metadata,
    sa.Column("key", sa.Text, primary_key=True),
    sa.Column("fingerprint", sa.Text, nullable=False),
    sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
    sa.Column("created_at", sa.Float(53), nullable=False),
)

job_tags = sa.Table(
    "job_tags", metadata,
    sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("tag", sa.Text, primary_key=True),
)

# An experiment job's files (CSV, PNG, JSON, its plan's recording), in the store so any API replica
# serves them; deleted with their job.
artifacts = sa.Table(
    "artifacts", metadata,
    sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("name", sa.Text, primary_key=True),
    sa.Column("media_type", sa.Text, nullable=False),
    sa.Column("content", sa.LargeBinary, nullable=False),
)

# An experiment's trials while its run shares them out over the workers (service/trial_sharing.py): what
# to call (a function of core.experiments, and the experiment's config as JSON), then one row per trial,
# claimed under a lease as jobs are. A finished trial keeps its row (JSON), so a run taken over after
# its worker vanished resumes with the trials done. Deleted with their job.
experiment_work = sa.Table(
    "experiment_work", metadata,
    sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("function", sa.Text, nullable=False),  # module:qualname
    sa.Column("config_type", sa.Text, nullable=False),  # module:qualname of a pydantic model
    sa.Column("config", sa.Text, nullable=False),
)

experiment_trials = sa.Table(
    "experiment_trials", metadata,
    sa.Column("job_id", sa.Text, sa.ForeignKey("experiment_work.job_id", ondelete="CASCADE"), primary_key=True),
    sa.Column("trial_index", sa.Integer, primary_key=True),
    sa.Column("level", sa.Integer, nullable=False),
    sa.Column("repetition", sa.Integer, nullable=False),
    sa.Column("seed", sa.BigInteger, nullable=False),
    sa.Column("status", sa.Text, nullable=False),  # pending | running | done | error | dropped
    sa.Column("claim", sa.Text),
    sa.Column("heartbeat_at", sa.Float(53)),
    sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
    sa.Column("row", sa.Text),  # done: the trial's row (JSON); error: what it raised
)

sa.Index("jobs_by_status", jobs.c.status, jobs.c.seq)
sa.Index("jobs_by_kind", jobs.c.kind, jobs.c.seq)
sa.Index("jobs_by_claim", jobs.c.claim, sqlite_where=jobs.c.claim.isnot(None), postgresql_where=jobs.c.claim.isnot(None))
_ACTIVE = jobs.c.status.in_(("queued", "running"))
sa.Index("jobs_active_by_client", jobs.c.client, sqlite_where=_ACTIVE, postgresql_where=_ACTIVE)
sa.Index("jobs_by_name", jobs.c.name, jobs.c.seq)
sa.Index("jobs_by_outcome", jobs.c.outcome, jobs.c.seq)
sa.Index("job_tags_by_tag", job_tags.c.tag, job_tags.c.job_id)
_OPEN_TRIAL = experiment_trials.c.status.in_(("pending", "running"))
sa.Index("experiment_trials_open", experiment_trials.c.status, sqlite_where=_OPEN_TRIAL, postgresql_where=_OPEN_TRIAL)
