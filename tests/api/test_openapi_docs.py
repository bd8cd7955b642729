"""The OpenAPI document: every schema has a description and an example that validates, with units."""

from __future__ import annotations

import re
from typing import Any

import jsonschema
import pytest
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from .support import AppClient

#: a number-valued property needs a description (carrying its unit) unless its name states the unit
UNIT_SUFFIXES = ("_kwh", "_minutes", "_seconds", "_c", "_c_per_kw", "_kwh_per_c")


@pytest.fixture(scope="module")
def doc(template_db: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from .support import copy_database, running_app

    db = copy_database(template_db, tmp_path_factory.mktemp("openapi") / "db.sqlite3")
    with running_app(db) as client:
        r = client.get("/openapi.json", token=None)
        assert r.status_code == 200
        out: dict[str, Any] = r.json()
        return out


def _registry(doc: dict[str, Any]) -> Registry:
    resource = Resource.from_contents(doc, default_specification=DRAFT202012)
    registry: Registry = Registry().with_resource("urn:microclear:openapi", resource)  # referencing leaves it untyped
    return registry


def _validator(doc: dict[str, Any], name: str) -> jsonschema.Draft202012Validator:
    schema = {"$ref": f"urn:microclear:openapi#/components/schemas/{name}"}
    return jsonschema.Draft202012Validator(
        schema, registry=_registry(doc), format_checker=jsonschema.Draft202012Validator.FORMAT_CHECKER
    )


def _schema_names(doc: dict[str, Any]) -> list[str]:
    return sorted(doc["components"]["schemas"])


def test_every_schema_has_a_description_and_an_example(doc: dict[str, Any]) -> None:
    missing = [
        name
        for name, schema in doc["components"]["schemas"].items()
        if not schema.get("description") or not schema.get("examples")
    ]
    assert missing == [], f"schemas without a description or an example: {missing}"


def test_every_example_validates_against_its_schema(doc: dict[str, Any]) -> None:
    errors = {}
    for name in _schema_names(doc):
        for example in doc["components"]["schemas"][name].get("examples", []):
            problems = [
                f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
                for e in _validator(doc, name).iter_errors(example)
            ]
            if problems:
                errors[name] = problems
    assert errors == {}


def test_an_invalid_example_is_caught(doc: dict[str, Any]) -> None:
    """The validation is real: a wrong type or a missing field fails."""
    assert list(_validator(doc, "IntervalPrice").iter_errors({"t": "three"}))
    assert not list(
        _validator(doc, "IntervalPrice").iter_errors(doc["components"]["schemas"]["IntervalPrice"]["examples"][0])
    )


def _number_properties(schema: dict[str, Any]) -> dict[str, dict[str, Any]]:
    def numeric(s: dict[str, Any]) -> bool:
        if s.get("type") in ("number", "integer") and not s.get("enum"):
            return True
        if s.get("type") == "array":
            return numeric(s.get("items", {}))
        return any(numeric(x) for x in s.get("anyOf", []))

    return {k: v for k, v in schema.get("properties", {}).items() if numeric(v)}


def test_quantities_carry_units(doc: dict[str, Any]) -> None:
    """Every numeric field either names its unit (supply_kwh, interval_minutes) or describes it."""
    bare = []
    for name, schema in doc["components"]["schemas"].items():
        for prop, sub in _number_properties(schema).items():
            if prop in ("id", "t", "status") or prop.endswith("_id") or prop.endswith(UNIT_SUFFIXES):
                continue
            if prop in ("version", "agent_count", "step", "steps", "argmax_t", "horizon"):
                continue  # counts and indices: dimensionless
            if not sub.get("description"):
                bare.append(f"{name}.{prop}")
    assert bare == [], f"numeric fields without a unit in the name or a description: {bare}"
    prices = [
        f"{n}.{p}"
        for n, s in doc["components"]["schemas"].items()
        for p, v in s.get("properties", {}).items()
        if re.search(r"price", p) and "currency/kWh" not in v.get("description", "")
    ]
    assert prices == [], f"prices without currency/kWh: {prices}"


#: the token endpoint's own refusals (OAuth 2.0 clients read `error`); its 413, 415, 429… are problems
OAUTH_ERRORS = {("post", "/openadr3/3.0.1/auth/token", "400"), ("post", "/openadr3/3.0.1/auth/token", "401")}


def test_errors_are_documented_as_problems(doc: dict[str, Any]) -> None:
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for code, response in op["responses"].items():
                if (method, path, code) in OAUTH_ERRORS:  # RFC 6749 §5.2 has its own body, with the problem's members
                    assert list(response["content"]) == ["application/json"]
                    assert response["content"]["application/json"]["schema"]["$ref"].endswith("/OAuthTokenError")
                elif code[0] in "45":
                    content = response["content"]
                    assert list(content) == ["application/problem+json"], (method, path, code)
                    assert content["application/problem+json"]["schema"]["$ref"].endswith("/Problem")
            if op.get("security"):
                assert {"401", "403"} <= set(op["responses"]), (method, path)


def test_real_answers_match_the_documented_schemas(client: AppClient, doc: dict[str, Any]) -> None:
    """What the service sends validates against what it documents (a paper clearing)."""
    from .support import paper_community

    c = paper_community(client)
    run = client.post("/clear", json={"community_id": c.id}).json()
    checks = {
        "RunRead": run,
        "CommunityRead": client.get(f"/communities/{c.id}").json(),
        "AgentRead": client.get(f"/communities/{c.id}/agents/{c.agents['b1']}").json(),
        "DashboardRead": client.get(f"/communities/{c.id}/dashboard/data").json(),
        "Problem": client.get("/clearings/999").json(),
    }
    for name, body in checks.items():
        errors = [e.message for e in _validator(doc, name).iter_errors(body)]
        assert errors == [], (name, errors)


def test_every_example_is_accepted_by_the_model_it_documents() -> None:
    """The examples are checked against the pydantic models themselves, not only the document
    built from them: a renamed or retyped field fails here."""
    from pydantic import BaseModel, TypeAdapter

    import microclear_client.enums as enums
    import microclear_client.models as schemas
    from service import bridge
    from service.web.openapi import EXAMPLES

    unknown, rejected = [], {}
    for name, example in EXAMPLES.items():
        model = next((getattr(m, name) for m in (schemas, bridge, enums) if hasattr(m, name)), None)
        if model is None:
            if name != "Problem":  # the RFC 9457 problem is a hand-written schema
                unknown.append(name)
            continue
        try:
            if isinstance(model, type) and issubclass(model, BaseModel):
                model.model_validate(example)
            else:
                TypeAdapter(model).validate_python(example)
        except ValueError as exc:
            rejected[name] = str(exc)
    assert unknown == [] and rejected == {}


def test_the_docs_pages_load_their_assets_from_the_service_only(client: AppClient) -> None:
    """/docs and /redoc name no CDN: Swagger UI and ReDoc come from the package (served here),
    and their policy lets the browser load nothing from another origin (the browser test,
    tests/integration/test_docs_browser.py, runs them with the network cut off)."""
    import re

    for path, asset in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        page = client.get(path, token=None)
        assert page.status_code == 200, page.text
        assert re.findall(r"https?://", page.text) == [], path
        assert "default-src 'self'" in page.headers["content-security-policy"]
        (src,) = re.findall(r'src="([^"]*' + re.escape(asset) + ')"', page.text)
        served = client.get(src, token=None)
        assert served.status_code == 200 and len(served.content) > 100_000, src
