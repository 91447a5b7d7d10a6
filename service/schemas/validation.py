"""Validation failures as the API's messages (``field.path[i]: expected ..., got ...``), and the
parsing of a request dict (the gRPC servicer's, the WebSocket's) with the REST API's models."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from service.errors import InvalidRequest
from service.schemas.common import ModelLimits, RequestModel
from service.schemas.controls import UNION_TAGS


def format_loc(loc: tuple) -> str:
    """('history', 'poses', 3) -> 'history.poses[3]' (drops FastAPI's leading 'body')."""
    out = ""
    for i, part in enumerate(loc):
        if i == 0 and part == "body":
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("float", "int", "none", "str") + UNION_TAGS:  # union branch tags
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def _type_name(v: Any) -> str:
    return {bool: "a boolean", str: "a string", dict: "an object", list: "a list", type(None): "null",
            int: "an integer", float: "a number"}.get(type(v), type(v).__name__)


_EXPECTED = {
    "float_type": "a number", "float_parsing": "a number", "int_type": "an integer",
    "int_parsing": "an integer", "int_from_float": "an integer", "string_type": "a string",
    "list_type": "a list", "model_type": "an object", "dict_type": "an object",
    "model_attributes_type": "an object", "bool_type": "a boolean",
}


def format_pydantic_errors(errors: list[dict]) -> list[str]:
    """Turn pydantic/FastAPI error dicts into ``field: expected X, got Y`` lines (deduplicated)."""
    lines: list[str] = []
    for e in errors:
        loc, kind = format_loc(tuple(e.get("loc", ()))), e.get("type", "")
        if kind == "missing" and loc == "body":  # FastAPI: an empty body
            msg = "body: expected a JSON object (the body is not valid JSON)"
        elif kind == "missing":
            msg = f"{loc}: required field missing"
        elif kind == "extra_forbidden":
            msg = f"{loc}: unknown field"
        elif kind in ("json_invalid", "json_type"):
            msg = "body: expected a JSON object (the body is not valid JSON)"
        elif kind in _EXPECTED:
            msg = f"{loc}: expected {_EXPECTED[kind]}, got {_type_name(e.get('input'))}"
        else:
            msg = f"{loc}: {e.get('msg', 'invalid value')}"
        if msg not in lines:
            lines.append(msg)
    return lines


def parse_request(model: type[RequestModel], data: Any, limits: ModelLimits, prefix: str = ""):
    """``parse_model`` then ``to_spec``: the engine's numpy spec of a request dict."""
    return parse_model(model, data, prefix).to_spec(limits)


def parse_model(model: type[RequestModel], data: Any, prefix: str = "") -> RequestModel:
    """Validate a request dict (the gRPC servicer's, built from a protobuf message) into its model.

    Args:
        model: GenerateRequest, ReconstructRequest, StreamStartIn or StreamControlsIn.
        data: the request as a dict of JSON values.
        prefix: prepended to field paths of type errors (``start.`` for a stream's start).
    Returns:
        The validated request model (``to_spec(limits)`` gives the engine's numpy spec).
    Raises:
        InvalidRequest with messages formatted as the HTTP API's.
    """
    try:
        return model.model_validate(data)
    except ValidationError as e:
        lines = [prefix + line if not line.startswith("body") else line
                 for line in format_pydantic_errors(e.errors(include_url=False))]
        raise InvalidRequest(lines[0], lines) from None
