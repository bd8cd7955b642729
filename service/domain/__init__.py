"""The domain layer: communities, agents, runs, shaping and job handlers; a Session and a caller in, schemas out."""
