"""The ``microclear`` command: research commands on scenario files and the service's commands."""

from service.cli.scenarios import main

__all__ = ["main"]
