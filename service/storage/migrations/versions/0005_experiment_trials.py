"""Experiment trials shared out over the workers: what to call, and one leased row per trial.

Revision ID: 0005
Revises: 0004
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "experiment_work",
        sa.Column("job_id", sa.Text, sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("function", sa.Text, nullable=False),
        sa.Column("config_type", sa.Text, nullable=False),
        sa.Column("config", sa.Text, nullable=False),
    )
    op.create_table(
        "experiment_trials",
        sa.Column("job_id", sa.Text, sa.ForeignKey("experiment_work.job_id", ondelete="CASCADE"), primary_key=True),
        sa.Column("trial_index", sa.Integer, primary_key=True),
        sa.Column("level", sa.Integer, nullable=False),
        sa.Column("repetition", sa.Integer, nullable=False),
        sa.Column("seed", sa.BigInteger, nullable=False),
        sa.Column("status", sa.Text, nullable=False),
        sa.Column("claim", sa.Text),
        sa.Column("heartbeat_at", sa.Float(53)),
        sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
        sa.Column("row", sa.Text),
    )
    open_trial = sa.text("status IN ('pending', 'running')")
    op.create_index("experiment_trials_open", "experiment_trials", ["status"], sqlite_where=open_trial,
                    postgresql_where=open_trial)


def downgrade() -> None:
    op.drop_index("experiment_trials_open", table_name="experiment_trials")
    op.drop_table("experiment_trials")
    op.drop_table("experiment_work")
