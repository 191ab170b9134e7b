"""Holds the client to the server's OpenAPI document: every route it calls, every body it
sends and every model it parses must match the server's, name for name.

    python -m dacoop_client.drift http://127.0.0.1:8080     # or a saved openapi.json

prints what drifted and exits 1; CI runs it (tests/test_drift.py) against the server it
starts, so a route or field renamed on either side fails the build.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from typing import Any, Dict, List, Optional

from ._api import BODIES, ROUTES
from .models import MODELS, _hints, api_fields


def _model_of(tp: Any) -> Optional[type]:
    """The model a field holds (directly, in a list, or optionally), if any."""
    if dataclasses.is_dataclass(tp):
        return tp  # type: ignore[return-value]
    for a in typing.get_args(tp):
        m = _model_of(a)
        if m is not None:
            return m
    return None


def _refs(prop: Dict[str, Any]) -> List[str]:
    """The schema names a property refers to, however it is wrapped."""
    out = []
    ref = prop.get("$ref")
    if isinstance(ref, str):
        out.append(ref.rsplit("/", 1)[-1])
    for key in ("items",):
        if isinstance(prop.get(key), dict):
            out += _refs(prop[key])
    for key in ("oneOf", "anyOf", "allOf"):
        for p in prop.get(key, []) or []:
            if isinstance(p, dict):
                out += _refs(p)
    return out


def properties(schema: Dict[str, Any], schemas: Dict[str, Any], depth: int = 0) -> Dict[str, Any]:
    """A schema's properties, with those it composes (``allOf``, as serde's ``flatten``
    comes out) resolved through their ``$ref``s."""
    out: Dict[str, Any] = {}
    if depth > 8:
        return out
    ref = schema.get("$ref")
    if isinstance(ref, str):
        out.update(properties(schemas.get(ref.rsplit("/", 1)[-1], {}), schemas, depth + 1))
    for part in schema.get("allOf", []) or []:
        if isinstance(part, dict):
            out.update(properties(part, schemas, depth + 1))
    out.update(schema.get("properties", {}) or {})
    return out


def check(doc: Dict[str, Any]) -> List[str]:
    """What in the client does not match ``doc`` (an OpenAPI document); empty when
    nothing drifted."""
    problems: List[str] = []
    paths = doc.get("paths", {})
    for name, (method, path, op_id) in ROUTES.items():
        ops = paths.get(path)
        if ops is None:
            problems.append(f"route {name}: the server has no path {path}")
            continue
        op = ops.get(method.lower())
        if op is None:
            problems.append(f"route {name}: the server has no {method} {path}")
        elif op.get("operationId") != op_id:
            problems.append(
                f"route {name}: {method} {path} is the server's {op.get('operationId')!r}, "
                f"not {op_id!r}"
            )
    schemas = doc.get("components", {}).get("schemas", {})
    for model in MODELS:
        sname = model.SCHEMA  # type: ignore[attr-defined]
        schema = schemas.get(sname)
        if schema is None:
            problems.append(f"model {model.__name__}: the server has no schema {sname}")
            continue
        props = properties(schema, schemas)
        ours = set(api_fields(model))
        for f in sorted(ours - set(props)):
            problems.append(f"model {model.__name__}: field {f!r} is not in the server's {sname}")
        for f in sorted(set(props) - ours):
            problems.append(f"model {model.__name__}: the server's {sname} has {f!r}, the client does not")
        hints = _hints(model)
        for f in sorted(ours & set(props)):
            nested = _model_of(hints[f])
            if nested is None:
                continue
            want = nested.SCHEMA  # type: ignore[attr-defined]
            if want not in _refs(props[f]):
                problems.append(
                    f"model {model.__name__}: field {f!r} is a {want} in the client, "
                    f"the server's {sname}.{f} is {json.dumps(props[f])[:120]}"
                )
    for route, (sname, fields) in BODIES.items():
        props = properties(schemas[sname], schemas) if sname in schemas else None
        if props is None:
            problems.append(f"body of {route}: the server has no schema {sname}")
            continue
        for f in fields:
            if f not in props:
                problems.append(f"body of {route}: field {f!r} is not in the server's {sname}")
    return problems


def load(source: str) -> Dict[str, Any]:
    if source.startswith(("http://", "https://")):
        import httpx

        url = source.rstrip("/")
        if not url.endswith("openapi.json"):
            url += "/api/v1/openapi.json"
        return httpx.get(url, timeout=10).raise_for_status().json()
    with open(source) as f:
        return json.load(f)


def main(argv: Optional[List[str]] = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m dacoop_client.drift URL|openapi.json", file=sys.stderr)
        return 2
    problems = check(load(args[0]))
    for p in problems:
        print(p)
    if not problems:
        print(f"the client matches the server's OpenAPI document ({len(ROUTES)} routes, "
              f"{len(MODELS)} models)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
