"""Alembic environment: migrations run on the engine the server hands over (server.store.db)."""

from alembic import context
from sqlmodel import SQLModel

import server.store.models  # noqa: F401  (registers every table on SQLModel.metadata)

config = context.config
engine = config.attributes["engine"]

with engine.begin() as connection:
    context.configure(
        connection=connection,
        target_metadata=SQLModel.metadata,
        render_as_batch=connection.dialect.name == "sqlite",
    )
    context.run_migrations()
