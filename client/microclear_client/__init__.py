"""A typed Python client of the microclear API, sync (:class:`Client`) and async (:class:`AsyncClient`).

::

    from microclear_client import Client

    with Client("http://127.0.0.1:8000", token=admin_token) as admin:
        community = admin.create_community({"name": "Elm Street", "horizon": 6, "price_threshold": 0.3})
        run = admin.clear(community.id)           # waits for the run (follows 202 + Location)
        print(run.prices, run.max_price)

Answers are the service's own Read models (:mod:`microclear_client.models`), so the client and the
server cannot drift; every error is a :class:`MicroclearError` carrying the problem document's
members.  :data:`ROUTES` maps every route of the API to its call.
"""

from microclear_client._async import AsyncClient
from microclear_client._core import ROUTES, Call, JobEvent, MicroclearError, RetryPolicy, Route
from microclear_client._sync import Client

__all__ = ["ROUTES", "AsyncClient", "Call", "Client", "JobEvent", "MicroclearError", "RetryPolicy", "Route"]
