"""Persistence: the engine and units of work, the ORM, every query, and the job queue."""
