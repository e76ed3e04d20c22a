"""Who sent a message, on which channel, and whether it is new: the run key's authenticators.

Every service of a run holds the same random key (the launcher makes one per run; `ctm key`
makes one for services started by hand, bound to its run id). Each message a service publishes
carries, as its Zenoh attachment, a seal: a 16-byte tag, the sender's 8-byte counter on that
channel (big-endian; it grows with every message) and the sender's name. The tag is keyed
BLAKE2b (RFC 7693's MAC mode) of the key expression, the sender, the counter and the payload, so
a message is bound to its run (the run id is in the key expression), its channel and its place
in the sender's stream, the way TLS binds a record to its sequence number:

    tag = BLAKE2b-128(key = run key, data = key_expr ‖ 0x00 ‖ sender ‖ 0x00 ‖ counter ‖ payload)
    attachment = tag ‖ counter ‖ sender

A process without the key cannot make a tag (a forgery); a message re-sent unchanged is
recognised by its counter, not newer than the newest its receiver holds from that sender on that
channel (a replay); a message of one channel re-sent on another, or of another run under the
same key, fails its tag. Queries (`ctm arm`, the scenario handshake) are sealed the same way,
with a counter the asker chooses (the wall-clock time in ns, or a random nonce) and the reply
sealed with the query's counter, so a reply answers that query only.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import NamedTuple

KEY_BYTES = 32
TAG_BYTES = 16
COUNTER_BYTES = 8


class RunKeyError(ValueError):
    """A key that cannot be used, with the reason."""


class Origin(NamedTuple):
    """Who sealed a message (a service's name, or a token key in the handshake) and its counter."""

    sender: str
    counter: int


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def new_nonce() -> int:
    return secrets.randbits(8 * COUNTER_BYTES)


def _hasher(key: bytes, channel: str, sender: str):
    hasher = hashlib.blake2b(key=key, digest_size=TAG_BYTES)
    hasher.update(f"{channel}\0{sender}\0".encode())
    return hasher


class Sealer:
    """Seals what one sender puts on one channel, counting its messages (the key and the channel's
    prefix hashed once)."""

    def __init__(self, key: bytes, channel: str, sender: str) -> None:
        self._prefix = _hasher(key, channel, sender)
        self._sender = sender.encode()
        self.counter = 0

    def seal(self, payload: bytes, counter: int | None = None) -> bytes:
        """The attachment of `payload`: with the next counter, or with `counter` (a query's)."""
        if counter is None:
            counter, self.counter = self.counter, self.counter + 1
        packed = counter.to_bytes(COUNTER_BYTES, "big")
        hasher = self._prefix.copy()
        hasher.update(packed)
        hasher.update(payload)
        return hasher.digest() + packed + self._sender


def seal(key: bytes, channel: str, sender: str, counter: int, payload: bytes) -> bytes:
    """The attachment of one message (see the module's docstring)."""
    return Sealer(key, channel, sender).seal(payload, counter)


def verify(key: bytes, channel: str, payload: bytes, attachment: bytes | None) -> Origin | None:
    """The Origin of `payload` received on `channel`, if `attachment` is its seal under `key`; else
    None (constant-time comparison of the tag)."""
    return Verifier(key).verify(channel, payload, attachment)


class Verifier:
    """`verify` for one key, with the keyed hash of each channel and sender prepared once: a
    receiver checks every message of a run's few channels and senders."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self._prefixes: dict[tuple[str, str], object] = {}

    def verify(self, channel: str, payload: bytes, attachment: bytes | None) -> Origin | None:
        if attachment is None or len(attachment) <= TAG_BYTES + COUNTER_BYTES:
            return None
        packed, sender_bytes = attachment[TAG_BYTES:TAG_BYTES + COUNTER_BYTES], attachment[TAG_BYTES + COUNTER_BYTES:]
        try:
            sender = sender_bytes.decode()
        except UnicodeDecodeError:
            return None
        if "\0" in sender:
            return None
        prefix = self._prefixes.get((channel, sender)) or _hasher(self.key, channel, sender)
        hasher = prefix.copy()
        hasher.update(packed)
        hasher.update(payload)
        if not hmac.compare_digest(hasher.digest(), attachment[:TAG_BYTES]):
            return None
        self._prefixes.setdefault((channel, sender), prefix)  # only what the key proved: a run's few senders
        return Origin(sender, int.from_bytes(packed, "big"))


class Freshness:
    """The newest counter a receiver holds per channel and sender: a message is fresh only if its
    counter is above it (then it becomes the newest)."""

    def __init__(self) -> None:
        self.newest: dict[tuple[str, str], int] = {}

    def fresh(self, channel: str, origin: Origin) -> bool:
        if origin.counter <= self.newest.get((channel, origin.sender), -1):
            return False
        self.newest[(channel, origin.sender)] = origin.counter
        return True


def key_text(key: bytes, run: str) -> str:
    """A key file's text: the key in hex and the run it is for, on one line."""
    return f"{key.hex()} {run}\n"


def parse_key(text: str, source: str, run: str) -> bytes:
    """The key in a key file's text for run `run`, or a RunKeyError naming `source` and what is wrong:
    a key serves the one run it was made for, so that another run never takes its messages."""
    fields = text.split()
    try:
        key = bytes.fromhex(fields[0]) if fields else b""
    except ValueError:
        raise RunKeyError(f"{source}: not a ctm run key (expected {2 * KEY_BYTES} hex digits and the run id)") from None
    if len(key) != KEY_BYTES:
        raise RunKeyError(f"{source}: a ctm run key has {KEY_BYTES} bytes, this one {len(key)}")
    if len(fields) != 2:
        raise RunKeyError(f"{source}: a key file names the run it is for (`ctm key --run {run} --out FILE`)")
    if fields[1] != run:
        raise RunKeyError(f"{source} is the key of run {fields[1]}, not of run {run}: a key serves one run only, "
                          f"make one for this run (`ctm key --run {run} --out FILE`)")
    return key
