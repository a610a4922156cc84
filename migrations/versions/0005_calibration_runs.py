"""Calibration runs: a rig calibration under way outside the pipeline (its stage and progress, as the client
computing it reports them), so the dashboard shows it in progress until it is uploaded, fails or times out.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-22
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import store.db

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "calibration_runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("rig_id", sa.Integer(), nullable=False),
        sa.Column("kinds", sa.JSON(), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("stage", sa.String(length=200), nullable=False),
        sa.Column("progress", sa.Double(), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("calibrations", sa.JSON(), nullable=False),
        sa.Column("operator_id", sa.Integer(), nullable=True),
        sa.Column("timeout_s", sa.Integer(), nullable=False),
        sa.Column("started_at", store.db.UTCDateTime(timezone=True), nullable=False),
        sa.Column("updated_at", store.db.UTCDateTime(timezone=True), nullable=False),
        sa.Column("expires_at", store.db.UTCDateTime(timezone=True), nullable=False),
        sa.Column("finished_at", store.db.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(["operator_id"], ["users.id"], name=op.f("fk_calibration_runs_operator_id_users"),
                                ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["rig_id"], ["rigs.id"], name=op.f("fk_calibration_runs_rig_id_rigs"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibration_runs")),
    )
    with op.batch_alter_table("calibration_runs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_calibration_runs_rig_id"), ["rig_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_calibration_runs_state"), ["state"], unique=False)
        batch_op.create_index("uq_calibration_runs_running_rig_id", ["rig_id"], unique=True,
                              sqlite_where=sa.text("state = 'running'"), postgresql_where=sa.text("state = 'running'"))


def downgrade() -> None:
    with op.batch_alter_table("calibration_runs", schema=None) as batch_op:
        batch_op.drop_index("uq_calibration_runs_running_rig_id")
        batch_op.drop_index(batch_op.f("ix_calibration_runs_state"))
        batch_op.drop_index(batch_op.f("ix_calibration_runs_rig_id"))
    op.drop_table("calibration_runs")
