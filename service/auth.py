"""Optional API-key check shared by REST (``Authorization`` header) and gRPC (``authorization`` metadata)."""

from __future__ import annotations

import hmac


def bearer_ok(authorization: str | None, key: bytes | None) -> bool:
    """True when auth is off (``key`` is None) or ``authorization`` is ``Bearer <key>``.

    The token comparison takes constant time (``hmac.compare_digest``) so it leaks nothing about
    how much of a guessed key is right; the scheme name is case-insensitive (RFC 7235).
    """
    if key is None:
        return True
    if not authorization:
        return False
    scheme, _, token = authorization.strip().partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(token.strip().encode("utf-8", "surrogateescape"), key)
