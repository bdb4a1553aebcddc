"""The broker backend's bookkeeping: when a queued job's message was last published (the reconciler
publishes again what was lost), and a running job's heartbeat (its lease; a stale one is re-queued).

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("published_at", sa.Float(53)))
    op.add_column("jobs", sa.Column("heartbeat_at", sa.Float(53)))


def downgrade() -> None:
    op.drop_column("jobs", "heartbeat_at")
    op.drop_column("jobs", "published_at")
