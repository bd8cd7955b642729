"""ven_client, ven_access_token: OAuth 2.0 client credentials for OpenADR 3 VENs

Revision ID: 0026
Revises: 0025
Create Date: 2026-12-25 01:00:00

A building (an agent) may hold one VEN client: a public ``client_id`` and a secret stored only
as its SHA-256. The OpenADR 3 token endpoint (``POST /openadr3/3.0.1/auth/token``, RFC 6749
§4.4) exchanges them for short-lived bearer tokens, stored hashed with their scope and expiry
(docs/openadr.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0026"
down_revision: str | None = "0025"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "ven_client",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("agent_id", sa.Integer(), sa.ForeignKey("agent.id", ondelete="CASCADE"), nullable=False, unique=True),
        sa.Column("client_id", sa.String(64), nullable=False, unique=True),
        sa.Column("secret_hash", sa.String(64), nullable=False),
        sa.Column("scope", sa.String(200), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_table(
        "ven_access_token",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("ven_client_id", sa.Integer(), sa.ForeignKey("ven_client.id", ondelete="CASCADE"), nullable=False),
        sa.Column("token_hash", sa.String(64), nullable=False, unique=True),
        sa.Column("scope", sa.String(200), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_ven_access_token_client_expiry", "ven_access_token", ["ven_client_id", "expires_at"])


def downgrade() -> None:
    op.drop_index("ix_ven_access_token_client_expiry", table_name="ven_access_token")
    op.drop_table("ven_access_token")
    op.drop_table("ven_client")
