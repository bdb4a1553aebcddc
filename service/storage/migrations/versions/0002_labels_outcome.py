"""Jobs a person can find: a name, tags (shown on the job, and a table to filter by), the outcome.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("name", sa.Text))
    op.add_column("jobs", sa.Column("tags", sa.Text, nullable=False, server_default="[]"))
    op.add_column("jobs", sa.Column("outcome", sa.Text))
    op.create_index("jobs_by_name", "jobs", ["name", "seq"])
    op.create_index("jobs_by_outcome", "jobs", ["outcome", "seq"])
    op.create_table(
        "job_tags",
        sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("tag", sa.Text, primary_key=True),
    )
    op.create_index("job_tags_by_tag", "job_tags", ["tag", "job_id"])
    # Jobs finished before outcomes were stored: a failed job's outcome is known without its result.
    op.execute("UPDATE jobs SET outcome = 'failed' WHERE status = 'failed'")
    # A succeeded solve's outcome is its result's status; a succeeded learn produced its values.
    status = "json_extract(result, '$.status')" if op.get_bind().dialect.name == "sqlite" else "(result::json ->> 'status')"
    op.execute(f"UPDATE jobs SET outcome = CASE WHEN kind = 'solve' THEN {status} ELSE 'solved' END "
               "WHERE status = 'succeeded' AND result IS NOT NULL")


def downgrade() -> None:
    op.drop_table("job_tags")
    op.drop_index("jobs_by_outcome", "jobs")
    op.drop_index("jobs_by_name", "jobs")
    op.drop_column("jobs", "outcome")
    op.drop_column("jobs", "tags")
    op.drop_column("jobs", "name")
