"""RFC 9457 problem documents as the service writes them: the media type and the base of every ``type``.

A refusal's ``type`` is ``PROBLEM_BASE`` + a slug (``…/problems/shaping-cap-exceeded``); the slugs
and their titles are listed at ``GET /problems`` and in docs/api.md.
"""

from __future__ import annotations

__all__ = ["MEDIA_TYPE", "PROBLEM_BASE"]

PROBLEM_BASE = "https://microclear.dev/problems/"
MEDIA_TYPE = "application/problem+json"
