"""Alembic migrations of the store's database (run programmatically by tem_continual.store)."""
