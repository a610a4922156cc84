"""Fitted models: ``fit_error`` and ``lobe_count`` columns, read from each model's parameters and
diagnostics, so the materials list sorts and filters on fit quality in the database.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from store.fitted_models import reported_fit_error, reported_lobe_count

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_models = sa.table("fitted_models", sa.column("id", sa.Integer), sa.column("parameters", sa.JSON),
                   sa.column("diagnostics", sa.JSON), sa.column("fit_error", sa.Float),
                   sa.column("lobe_count", sa.Integer))


def upgrade() -> None:
    with op.batch_alter_table("fitted_models", schema=None) as batch_op:
        batch_op.add_column(sa.Column("fit_error", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("lobe_count", sa.Integer(), nullable=True))
    connection = op.get_bind()
    rows = connection.execute(sa.select(_models.c.id, _models.c.parameters, _models.c.diagnostics)).all()
    for row in rows:  # the existing versions, read as add_fitted_model reads new ones
        connection.execute(_models.update().where(_models.c.id == row.id).values(
            fit_error=reported_fit_error(row.parameters, row.diagnostics),
            lobe_count=reported_lobe_count(row.parameters, row.diagnostics)))


def downgrade() -> None:
    with op.batch_alter_table("fitted_models", schema=None) as batch_op:
        batch_op.drop_column("lobe_count")
        batch_op.drop_column("fit_error")
