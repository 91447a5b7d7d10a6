"""A caller's inputs as the request's JSON parts, shared by both transports.

Nothing is checked here that the server checks: values pass through (numbers as floats, ``None``
and NaN as missing where the request allows it) so that the server's messages, which name the
field, are what a caller sees. The gRPC side checks only what protobuf cannot carry
(``modiff.client.grpc``).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from modiff.client.errors import InvalidArgument
from modiff.client.types import Command, History

DEFAULT_SESSION_ID = "python-client"  # used when a call names none: the same request, the same frames


def number(v):
    """A float for any real number (numpy scalars included); anything else unchanged for the server to judge."""
    if isinstance(v, (bool, np.bool_)) or v is None:
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    return v


def rows(value, missing_as_none: bool = False) -> list[list]:
    """Rows of numbers (array-like (N, K)) as lists of floats; with ``missing_as_none``, NaN becomes None."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    out = []
    for row in value:
        if isinstance(row, np.ndarray):
            row = row.tolist()
        row = [number(v) for v in row]
        if missing_as_none:
            row = [None if isinstance(v, float) and math.isnan(v) else v for v in row]
        out.append(row)
    return out


def is_segments(controls) -> bool:
    """Whether ``controls`` are command segments (dicts or ``Command``) rather than rows."""
    if isinstance(controls, np.ndarray):
        return False
    controls = list(controls)
    return bool(controls) and isinstance(controls[0], (Mapping, Command))


def segment(item, i: int) -> dict:
    """One command segment as its JSON object."""
    if isinstance(item, Command):
        return item.to_dict()
    if isinstance(item, Mapping):
        return {k: number(v) if k in ("speed", "turn_rate") else v for k, v in item.items()}
    raise TypeError(f"controls[{i}]: expected a command segment (a dict or Command) like the first one, "
                    f"got {type(item).__name__}")


def controls(value) -> list:
    """``controls`` as JSON: rows ``[dx, dz, dr]`` or command segments ``{"command", "frames", ...}``."""
    if is_segments(value):
        return [segment(item, i) for i, item in enumerate(value)]
    return rows(value)


def history(value) -> dict:
    """A ``History`` as ``{"poses", "controls"}`` lists."""
    return {"poses": rows(value.poses), "controls": rows(value.controls)}


def optional(**fields: Any) -> dict:
    """The fields that are not None (a request leaves out what the caller did not give)."""
    return {k: v for k, v in fields.items() if v is not None}


def required_history(value, why: str):
    """``value`` as a ``History``; ``InvalidArgument`` naming ``history`` when it is None."""
    h = History.of(value)
    if h is None:
        raise InvalidArgument(f"history: expected a history (at least history_frames poses and one control per "
                              f"pose), got none: {why}")
    return h
