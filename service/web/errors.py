"""Exception handlers: every 4xx and 5xx becomes an RFC 9457 problem (application/problem+json)."""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.problems import MEDIA_TYPE, ProblemError, problem_body

log = logging.getLogger("microclear.api")

#: a route's OpenAPI ``responses`` entry for an answer that is a problem, e.g. ``{404: PROBLEM}``
#: (:mod:`service.web.openapi` fills in the Problem schema)
PROBLEM: dict[str, Any] = {"content": {MEDIA_TYPE: {}}}

_HTTP_SLUGS = {
    400: "malformed-json",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
}


def problem_response(body: dict[str, Any], headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(body, status_code=int(body["status"]), media_type=MEDIA_TYPE, headers=headers)


def _clean_errors(errors: Any) -> list[dict[str, Any]]:
    out = []
    for e in errors:
        out.append(
            {"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        )
    return out


async def _problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ProblemError)
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else {}
    if exc.extra.get("retry_after") is not None:
        headers["Retry-After"] = str(int(exc.extra["retry_after"]))
    return problem_response(exc.to_dict(), headers or None)


async def _validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = _clean_errors(exc.errors())
    if any(e["type"] == "json_invalid" for e in errors):
        return problem_response(
            problem_body(400, "malformed-json", "the request body is not valid JSON", errors=errors)
        )
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    where = ".".join(x for x in first["loc"] if x != "body") or "request"
    detail = f"{where}: {first['msg']}" + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else "")
    return problem_response(problem_body(422, "validation", detail, errors=errors))


def _allowed_methods(request: Request) -> list[str]:
    """Every method the API serves on this path, from its OpenAPI document (routers included in
    routers are not flat in ``app.router.routes``, so the document is the public place to ask)."""
    methods: set[str] = set()
    paths: dict[str, Any] = request.app.openapi().get("paths", {})
    for template, operations in paths.items():
        pattern = "^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$"
        if re.match(pattern, request.url.path):
            methods |= {m.upper() for m in operations if m.upper() in _HTTP_METHODS}
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods)


_HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


async def _http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    slug = _HTTP_SLUGS.get(exc.status_code, "http-error")
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no route {request.method} {request.url.path}"
    headers = dict(exc.headers) if exc.headers else None
    if exc.status_code == 405:
        detail = f"{request.method} is not allowed on {request.url.path}"
        headers = {**(headers or {}), "Allow": ", ".join(_allowed_methods(request))}
    return problem_response(problem_body(exc.status_code, slug, detail), headers)


async def _integrity(request: Request, exc: Exception) -> JSONResponse:
    # a unique constraint lost a race with a concurrent request (the session was rolled back)
    return problem_response(problem_body(409, "conflict", "the change conflicts with data written concurrently; retry"))


def database_problem(exc: Exception) -> tuple[dict[str, Any], dict[str, str]]:
    """The problem for a database error: out of space → 507, busy / locked / unreachable → 503."""
    text = str(getattr(exc, "orig", exc)).lower()
    if "database or disk is full" in text or "no space left" in text or "disk full" in text:
        return (
            problem_body(507, "storage-full", "the database is out of space; nothing was written; retry later"),
            {"Retry-After": "30"},
        )
    return problem_body(503, "unavailable", "the database is busy or unreachable; retry"), {"Retry-After": "1"}


async def _operational(request: Request, exc: Exception) -> JSONResponse:
    log.warning("database error on %s %s: %s", request.method, request.url.path, type(exc).__name__)
    body, headers = database_problem(exc)
    return problem_response(body, headers)


async def _out_of_range(request: Request, exc: Exception) -> JSONResponse:
    # an id beyond the database's integer range (SQLite: OverflowError; PostgreSQL: 22003) names nothing
    if isinstance(exc, DataError) and getattr(getattr(exc, "orig", None), "sqlstate", None) != "22003":
        return await _operational(request, exc)
    return problem_response(problem_body(404, "not-found", f"no such id on {request.url.path} (out of range)"))


async def _internal(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(problem_body(500, "internal", "an unexpected error occurred; it has been logged"))


def install(app: FastAPI) -> None:
    app.add_exception_handler(ProblemError, _problem)
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(IntegrityError, _integrity)
    app.add_exception_handler(OperationalError, _operational)
    app.add_exception_handler(DBAPIError, _operational)
    app.add_exception_handler(DataError, _out_of_range)
    app.add_exception_handler(OverflowError, _out_of_range)
    app.add_exception_handler(Exception, _internal)
