"""Who sent a message: a per-run secret key and an authenticator per message.

Every service of a run holds the same random key (the launcher makes one per run; `ctm key`
makes one for services started by hand). Each message a service publishes carries, as its Zenoh
attachment, a 16-byte tag: keyed BLAKE2b of the payload (RFC 7693's MAC mode, a third of the cost
of HMAC-SHA256 here). A receiver computes the tag again and takes the message only if it matches:
a process on the network without the key can publish well-formed messages with the right seq,
but not the tag, so its Torques are never applied and its Events never end a log. Replays of a
real message are the message itself (same tick, same torque), and another run's have another key.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

KEY_BYTES = 32
TAG_BYTES = 16


class RunKeyError(ValueError):
    """A key that cannot be used, with the reason."""


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def tag(key: bytes, payload: bytes) -> bytes:
    return hashlib.blake2b(payload, key=key, digest_size=TAG_BYTES).digest()


def authentic(key: bytes, payload: bytes, attachment: bytes | None) -> bool:
    """Whether `attachment` is the tag of `payload` under `key` (constant-time comparison)."""
    return attachment is not None and hmac.compare_digest(tag(key, payload), attachment)


def key_text(key: bytes) -> str:
    return key.hex() + "\n"


def parse_key(text: str, source: str) -> bytes:
    """The key in a key file's text (hex), or a RunKeyError naming `source`."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise RunKeyError(f"{source}: not a ctm run key (expected {2 * KEY_BYTES} hex digits)") from None
    if len(key) != KEY_BYTES:
        raise RunKeyError(f"{source}: a ctm run key has {KEY_BYTES} bytes, this one {len(key)}")
    return key
