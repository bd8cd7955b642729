"""The web layer: the FastAPI app's routes, dependencies, middleware, problem handlers and OpenAPI.

The path of a request, outside in:

1. :mod:`service.web.middleware` — the pure ASGI middlewares of ``STACK``, in order:
   ``RequestId`` (``X-Request-ID``, access log), ``RecordMetrics``, ``ShedLoad`` (503
   ``overloaded``), ``LimitBody`` (413).
2. FastAPI routes it to one of :mod:`service.web.routes`.  Per-route policies are declared
   there, on the route: ``Idempotency-Key`` by the route class
   (:class:`service.web.idempotency.IdempotentRoute`, on the routers named ``idempotent``),
   the rate limit by a dependency (``dependencies=[RATE_LIMITED]``,
   :mod:`service.web.ratelimit`).  ``tests/api/test_policies.py`` lists the routes that need them.
3. The route's dependencies (:mod:`service.web.deps`: the runtime, the bearer token, the
   caller's unit of work) and its handler, which calls the domain layer (:mod:`service.domain`) only.
4. Errors become RFC 9457 problems in :mod:`service.web.errors`.
"""
