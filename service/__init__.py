"""microclear's service: the HTTP API, persistence, the solver worker and the CLI."""
