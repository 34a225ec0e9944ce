"""Sealed bus payloads: each session's zenoh traffic readable and writable only with its token.

zenoh's logins say who may join the bus, and its ACL which key expressions a login may use,
but the ACL is fixed when the router starts and cannot follow sessions made at run time. So a
worker with API keys seals what it publishes for a session, and accepts only sealed frames
for it: AES-256-GCM under a key derived from the session's token, the key expression as
associated data (a payload moved to another session's key does not open).

    key     = HKDF-SHA256(ikm = token (UTF-8), salt = b"xnect/v1/bus", info = session id
              (UTF-8), 32 bytes)
    payload = b"xs1" ‖ nonce (12 random bytes) ‖ AES-GCM ciphertext and tag (16 bytes)

A plain payload (msgpack: a map, first byte 0x80–0x8f or 0xde–0xdf) never starts with the
magic. ``xnect_client.bus`` carries the same three functions for clients; a contract test
opens each side's payloads with the other's.
"""

from __future__ import annotations

import os

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

MAGIC = b"xs1"
NONCE_BYTES = 12
SALT = b"xnect/v1/bus"


class SealError(ValueError):
    """A sealed payload that does not open: another key, another key expression, damaged."""


def session_key(token: str, session_id: str) -> bytes:
    """The 32-byte AES key of a session's bus payloads."""
    hkdf = HKDF(algorithm=hashes.SHA256(), length=32, salt=SALT, info=session_id.encode())
    return hkdf.derive(token.encode())


def is_sealed(data: bytes) -> bool:
    """Whether a payload is sealed (starts with the magic)."""
    return data[: len(MAGIC)] == MAGIC


def seal(key: bytes, key_expr: str, payload: bytes) -> bytes:
    """payload → sealed bytes for ``key_expr`` (len(payload) + 31 bytes)."""
    nonce = os.urandom(NONCE_BYTES)
    return MAGIC + nonce + AESGCM(key).encrypt(nonce, payload, key_expr.encode())


def unseal(key: bytes, key_expr: str, data: bytes) -> bytes:
    """Sealed bytes published on ``key_expr`` → the payload; raises SealError."""
    head = len(MAGIC) + NONCE_BYTES
    if not is_sealed(data) or len(data) < head + 16:
        raise SealError("not a sealed payload (expected the xs1 magic, a nonce and a tag)")
    try:
        return AESGCM(key).decrypt(data[len(MAGIC) : head], data[head:], key_expr.encode())
    except InvalidTag:
        raise SealError("the payload does not open with this session's key") from None
