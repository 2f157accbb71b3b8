"""scenes and revisits: the scenes table, the jobs' scene link

Revision ID: 0003
Revises: 0002
"""
from alembic import op
import sqlalchemy as sa


revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'scenes',
        sa.Column('id', sa.String(32), primary_key=True),
        sa.Column('tenant', sa.String(200), nullable=False),
        sa.Column('label', sa.String(500), nullable=True),
        sa.Column('metadata', sa.JSON(), nullable=True),
        sa.Column('config', sa.JSON(), nullable=True),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('reference', sa.JSON(), nullable=False),
        sa.Column('reference_version', sa.Integer(), nullable=False),
        sa.Column('references', sa.JSON(), nullable=True),
        sa.Column('visits', sa.Integer(), nullable=False),
        sa.Column('idempotency_key', sa.String(200), nullable=True),
        sa.Column('request_hash', sa.String(64), nullable=True),
        sa.UniqueConstraint('tenant', 'idempotency_key', name='uq_scenes_tenant_idempotency_key'),
    )
    op.create_index('ix_scenes_tenant_created', 'scenes', ['tenant', 'created_at', 'id'])
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('scene_id', sa.String(32), nullable=True))
        batch_op.add_column(sa.Column('scene_visit', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('compare_to', sa.String(16), nullable=True))
        batch_op.add_column(sa.Column('baseline', sa.JSON(), nullable=True))
        batch_op.create_index('ix_jobs_scene_id', ['scene_id'])
        batch_op.create_unique_constraint('uq_jobs_scene_visit', ['scene_id', 'scene_visit'])


def downgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_constraint('uq_jobs_scene_visit', type_='unique')
        batch_op.drop_index('ix_jobs_scene_id')
        batch_op.drop_column('baseline')
        batch_op.drop_column('compare_to')
        batch_op.drop_column('scene_visit')
        batch_op.drop_column('scene_id')
    op.drop_index('ix_scenes_tenant_created', 'scenes')
    op.drop_table('scenes')
