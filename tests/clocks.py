"""Test time: "now" a known distance after a whole hour, so a test never straddles an interval boundary."""

from __future__ import annotations

from datetime import UTC, datetime
from functools import cache


@cache
def hour_start_offset() -> float:
    """The clock offset (seconds) of the whole test session: now read one second after the whole
    hour in which the session asked first, for the session's own clock and every server process.

    One offset for the session, so a restarted server's "now" never goes back behind what it
    recorded before; the suite (well under 14 minutes) then never meets a quarter-hour boundary
    of a community created with the default start.
    """
    now = datetime.now(UTC)
    hour = now.replace(minute=0, second=0, microsecond=0)
    return 1.0 - (now - hour).total_seconds()
