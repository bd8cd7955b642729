"""microclear's service: the HTTP API, persistence, the solver worker and the CLI."""

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """The installed distribution's version (pyproject.toml's), or "unknown" when not installed."""
    try:
        return version("microclear")
    except PackageNotFoundError:
        return "unknown"
