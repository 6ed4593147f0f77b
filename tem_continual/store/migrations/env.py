"""Alembic environment for the store's database.

The store runs migrations itself (``HeadStore(..., upgrade=True)`` or ``tem-continual store
upgrade``), handing over an open connection in ``config.attributes["connection"]`` inside a
transaction it holds, so no alembic.ini is needed at runtime. For developers, the shipped
``tem_continual/store/alembic.ini`` lets the ``alembic`` command work too, with the database
given as ``-x url=...``.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from tem_continual.store.schema import metadata

config = context.config


def _url() -> str:
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
        "sqlalchemy.url"
    )
    if not url:
        raise SystemExit("give the database as: alembic -x url=sqlite:///store/store.db ...")
    return url


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=metadata)
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    context.configure(url=_url(), target_metadata=metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
    else:
        engine = create_engine(_url())
        with engine.connect() as conn:
            _run(conn)
            conn.commit()
