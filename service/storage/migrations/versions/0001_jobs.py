"""The job store as it was before migrations: jobs (with cost and client) and idempotency keys.

Databases made before Alembic was used already have some of it: a missing table is created, missing
columns (cost, client came after the first release) are added, and indexes are created if absent.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

_SEQ = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
_REAL = sa.Float(53)


def upgrade() -> None:
    inspector = sa.inspect(op.get_bind())
    tables = set(inspector.get_table_names())
    if "jobs" not in tables:
        op.create_table(
            "jobs",
            sa.Column("seq", _SEQ, primary_key=True, autoincrement=True),
            sa.Column("id", sa.Text, nullable=False, unique=True),
            sa.Column("kind", sa.Text, nullable=False),
            sa.Column("status", sa.Text, nullable=False),
            sa.Column("progress", _REAL, nullable=False, server_default="0"),
            sa.Column("message", sa.Text, nullable=False, server_default=""),
            sa.Column("created_at", _REAL, nullable=False),
            sa.Column("started_at", _REAL),
            sa.Column("finished_at", _REAL),
            sa.Column("request", sa.Text, nullable=False),
            sa.Column("options", sa.Text, nullable=False, server_default="{}"),
            sa.Column("result", sa.Text),
            sa.Column("problem", sa.Text),
            sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
            sa.Column("claim", sa.Text),
            sa.Column("cost", sa.BigInteger, nullable=False, server_default="0"),
            sa.Column("client", sa.Text),
            sqlite_autoincrement=True,
        )
    else:
        present = {column["name"] for column in inspector.get_columns("jobs")}
        if "cost" not in present:
            op.add_column("jobs", sa.Column("cost", sa.BigInteger, nullable=False, server_default="0"))
        if "client" not in present:
            op.add_column("jobs", sa.Column("client", sa.Text))
    if "idempotency" not in tables:
        op.create_table(
            "idempotency",
            sa.Column("key", sa.Text, primary_key=True),
            sa.Column("fingerprint", sa.Text, nullable=False),
            sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
            sa.Column("created_at", _REAL, nullable=False),
        )
    indexes = {index["name"] for index in inspector.get_indexes("jobs")} if "jobs" in tables else set()
    claim, status = sa.column("claim", sa.Text), sa.column("status", sa.Text)
    for name, columns, where in (
        ("jobs_by_status", ["status", "seq"], None),
        ("jobs_by_kind", ["kind", "seq"], None),
        ("jobs_by_claim", ["claim"], claim.isnot(None)),
        ("jobs_active_by_client", ["client"], status.in_(("queued", "running"))),
    ):
        if name not in indexes:
            op.create_index(name, "jobs", columns, sqlite_where=where, postgresql_where=where)


def downgrade() -> None:
    op.drop_table("idempotency")
    op.drop_table("jobs")
