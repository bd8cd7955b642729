"""Write the sync client, client/microclear_client/_sync.py, from the async one, client/microclear_client/_async.py.

    .venv/bin/python scripts/unasync.py            # write client/microclear_client/_sync.py
    .venv/bin/python scripts/unasync.py --check    # exit 1 if it is not what this script writes

The two clients differ only mechanically (``async``/``await``, httpx's ``AsyncClient`` and its
kin, ``asyncio.sleep``, ``aclose``/``__aenter__``...), so ``_async.py`` is the one source and
``_sync.py`` is made from it by the ordered :data:`SUBSTITUTIONS` below (as httpcore's
``scripts/unasync.py`` does).  The output needs no formatter: ``_async.py`` is written so that
removing ``async``/``await`` keeps ruff's layout (a long signature ends with a magic trailing
comma), and the one import line whose names change is re-sorted as ruff's isort sorts it.
tests/service/test_client_generated.py fails when the two files drift.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "client" / "microclear_client" / "_async.py"
TARGET = ROOT / "client" / "microclear_client" / "_sync.py"

HEADER = "# Generated from _async.py by scripts/unasync.py — do not edit\n"

#: (pattern, replacement), applied in order with ``re.MULTILINE``
SUBSTITUTIONS: list[tuple[str, str]] = [
    # _async.py's note that it is the source; the header takes its place
    (r"\A# The source of _sync\.py:.*\n", ""),
    # prose of the docstrings
    (r"\basynchronous\b", "synchronous"),
    # syntax: ``async def`` / ``async with`` / ``async for`` (in docstrings too), ``await x``
    (r"\basync (def|with|for)\b", r"\1"),
    (r"\bawait ", ""),
    # httpx: the client, its transport, a streamed response's reads
    (r"\bAsyncClient\b", "Client"),
    (r"\bAsyncBaseTransport\b", "BaseTransport"),
    (r"\baread\b", "read"),
    (r"\baiter_lines\b", "iter_lines"),
    # the context manager and closing
    (r"\b__aenter__\b", "__enter__"),
    (r"\b__aexit__\b", "__exit__"),
    (r"\baclose\b", "close"),
    # typing: an async generator, an awaitable sleep
    (r"\bAsyncIterator\b", "Iterator"),
    (r"\bAwaitable\[None\]", "None"),
    (r"\bAwaitable, ", ""),
    # the default sleep, and its module (time is imported for time.monotonic anyway)
    (r"\basyncio\.sleep\b", "time.sleep"),
    (r"^import asyncio\n", ""),
]

#: what must not be left in the output: an async construct no substitution handles
LEFTOVER = re.compile(r"\b(async|await|asyncio|Async\w*|Awaitable|aclose|aread|aiter_\w+|__aenter__|__aexit__)\b")

FROM_IMPORT = re.compile(r"^(from \S+ import )([\w, ]+)$", re.MULTILINE)


def _isort_key(name: str) -> tuple[int, str, str]:
    """ruff's isort order of imported names (``order-by-type``): CONSTANTS, Classes, functions."""
    kind = 0 if name.isupper() and len(name) > 1 else 1 if name[:1].isupper() else 2
    return (kind, name.lower(), name)


def _sort_names(match: re.Match[str]) -> str:
    names = [n.strip() for n in match.group(2).split(",")]
    return match.group(1) + ", ".join(sorted(names, key=_isort_key))


def unasync(source: str) -> str:
    """The sync module's text from the async module's: :data:`SUBSTITUTIONS`, then the names of a
    one-line ``from … import …`` they changed re-sorted, then :data:`HEADER` on top."""
    text = source
    for pattern, replacement in SUBSTITUTIONS:
        text = re.sub(pattern, replacement, text, flags=re.MULTILINE)
    unchanged = set(FROM_IMPORT.findall(source))
    text = FROM_IMPORT.sub(lambda m: m.group() if m.groups() in unchanged else _sort_names(m), text)
    left = [f"line {text.count(chr(10), 0, m.start()) + 1}: {m.group()}" for m in LEFTOVER.finditer(text)]
    if left:
        raise ValueError(f"{SOURCE.name}: async code no entry of SUBSTITUTIONS handles (add one): {', '.join(left)}")
    return HEADER + text


def generated() -> str:
    """What ``_sync.py`` must be: :func:`unasync` of ``_async.py`` as it is on disk."""
    return unasync(SOURCE.read_text(encoding="utf-8"))


def is_current() -> bool:
    """Whether ``_sync.py`` on disk is what this script writes."""
    return TARGET.exists() and TARGET.read_text(encoding="utf-8") == generated()


def stale_message() -> str:
    rel = TARGET.relative_to(ROOT)
    return f"{rel} is not generated from {SOURCE.name}: run `.venv/bin/python scripts/unasync.py` to regenerate it"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--check", action="store_true", help="exit 1 if _sync.py differs; write nothing")
    args = parser.parse_args(argv)
    if args.check:
        try:
            current = is_current()
        except ValueError as exc:
            print(exc, file=sys.stderr)
            return 1
        if not current:
            print(stale_message(), file=sys.stderr)
            return 1
        return 0
    try:
        text = generated()
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 1
    if not TARGET.exists() or TARGET.read_text(encoding="utf-8") != text:
        TARGET.write_text(text, encoding="utf-8")
        print(f"wrote {TARGET.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
