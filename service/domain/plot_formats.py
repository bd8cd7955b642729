"""The plot formats of :mod:`service.domain.charts` and their HTTP media types.

Apart from the charts themselves so that what names a format (the API's routes, the CLI)
does not import matplotlib: half a second of every server's and CLI run's start-up.
"""

from __future__ import annotations

FORMATS = ("svg", "png")
_MEDIA = {"svg": "image/svg+xml", "png": "image/png"}


def media_type(fmt: str) -> str:
    """The HTTP media type of a plot format."""
    return _MEDIA[fmt]
