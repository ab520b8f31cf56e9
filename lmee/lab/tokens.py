"""API tokens of the lab service (``lmee tokens``, ``lmee serve``): names, scopes, rigs.

A token is ``lmee_<id>_<secret>``: the id (8 hex digits) finds its row, the secret is 32
random bytes (``secrets.token_urlsafe``). The database keeps the SHA-256 of the whole token
and never the token itself: for a random secret of 256 bits a slow password hash buys
nothing (nobody can guess it), and SHA-256 lets every request be checked in microseconds.
The stored and the presented hashes are compared with :func:`hmac.compare_digest` (constant
time).

Scopes are ordered, each including the ones before it: ``read`` (every GET), ``queue``
(add, remove, move), ``operate`` (abort, pause, resume, stop), ``admin`` (tokens). A token
may be restricted to some rigs: then it sees every rig but changes only those rigs' items
and controls.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from lmee.errors import InputError

__all__ = ["SCOPES", "Token", "new_token", "token_hash", "split_token", "check_name", "allows"]

SCOPES = ("read", "queue", "operate", "admin")
_TOKEN = re.compile(r"^lmee_([0-9a-f]{8})_([A-Za-z0-9_-]{43,})$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@-]{0,63}$")


@dataclass(frozen=True)
class Token:
    """A token's row, without its secret."""
    id: str
    name: str
    scope: str
    rigs: tuple[str, ...] | None          # None: every rig
    created: float
    expires: float | None
    last_used: float | None
    revoked: float | None

    def allows(self, scope: str, rig: str | None = None) -> bool:
        return allows(self, scope, rig)

    def as_dict(self) -> dict:
        return {"name": self.name, "scope": self.scope, "rigs": list(self.rigs) if self.rigs else None,
                "created": self.created, "last_used": self.last_used, "expires": self.expires,
                "revoked": self.revoked}


def allows(token: Token, scope: str, rig: str | None = None) -> bool:
    """``token`` may do what ``scope`` needs (on ``rig``'s items or controls, when given)."""
    if SCOPES.index(token.scope) < SCOPES.index(scope):
        return False
    return rig is None or token.rigs is None or rig in token.rigs


def check_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise InputError(f"token name {name!r}: letters, digits and . _ @ - (at most 64), starting with a "
                         "letter or digit")
    return name


def check_scope(scope: str) -> str:
    if scope not in SCOPES:
        raise InputError(f"--scope {scope!r}: choose one of {', '.join(SCOPES)}")
    return scope


def new_token() -> tuple[str, str]:
    """A new token: (its id, the whole token to hand out once)."""
    tid = secrets.token_hex(4)
    return tid, f"lmee_{tid}_{secrets.token_urlsafe(32)}"


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def split_token(token: str) -> str | None:
    """The id of a well-formed token (None: not one of ours)."""
    m = _TOKEN.match(token.strip()) if isinstance(token, str) else None
    return m.group(1) if m else None


def same_hash(stored: str, token: str) -> bool:
    return hmac.compare_digest(stored.encode(), token_hash(token).encode())
