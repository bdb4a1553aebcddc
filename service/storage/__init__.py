"""The job store's database layer: one SQLAlchemy Core schema and engine for SQLite and PostgreSQL."""
