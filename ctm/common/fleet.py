"""The fleet credential: what an operator proves to the agents it asks, and what seals the run key.

A fleet key is a secret of 32 random bytes installed on each agent's machine and on the operator's
(`ctm fleet-key --out FILE`; `--fleet-key FILE` or $CTM_FLEET_KEY), like SSH's authorized keys or a
cluster's join token: it never travels. Two keys are derived from it (keyed BLAKE2b of a label),
one per use:

- requests: every query to an agent is sealed as a run's messages are (common/auth.py), on the
  query's key expression, by a sender name unique to the requesting process, with its wall-clock
  time in ns as the counter. An agent takes a request only if its seal holds and its time is
  within WINDOW_S of the agent's clock; one it has taken already (a replay, or the original after
  a stranger's replay overtook it) is not acted on again, only answered again with the replies it
  had.
- replies: each reply's payload is sealed (ChaCha20-Poly1305 under the second derived key, a
  random 12-byte nonce in front, `<reply key expression> 0x00 <request counter>` as associated
  data): the requester reads it and knows the agent wrote it for that request; a stranger who
  replays a request reads nothing of the answer.
- the run key: `Start.sealed_key` is the same AEAD of the run key, with `<agent>/<run>/<service>`
  as associated data: readable only by the agent it was sent to, for that service of that run.
"""

from __future__ import annotations

import hashlib
import os
import secrets

from ctm.common.auth import KEY_BYTES, Origin

FLEET_BYTES = 32
NONCE_BYTES = 12
SEALED_KEY_BYTES = NONCE_BYTES + KEY_BYTES + 16  # nonce, the run key, Poly1305's tag
WINDOW_S = 30.0  # how far a request's time may be from the agent's clock
FLEET_LABEL = "ctm-fleet"  # a fleet key file's second field: it is no run's key


class FleetKeyError(ValueError):
    """A fleet key that cannot be used, with the reason."""


def new_fleet_key() -> bytes:
    return secrets.token_bytes(FLEET_BYTES)


def fleet_key_text(key: bytes) -> str:
    return f"{key.hex()} {FLEET_LABEL}\n"


def parse_fleet_key(text: str, source: str) -> bytes:
    fields = text.split()
    try:
        key = bytes.fromhex(fields[0]) if len(fields) == 2 and fields[1] == FLEET_LABEL else b""
    except ValueError:
        key = b""
    if len(key) != FLEET_BYTES:
        raise FleetKeyError(f"{source}: not a ctm fleet key ({2 * FLEET_BYTES} hex digits and {FLEET_LABEL!r}; "
                            "`ctm fleet-key --out FILE` makes one)")
    return key


def derived(fleet: bytes, use: str) -> bytes:
    return hashlib.blake2b(use.encode(), key=fleet, digest_size=KEY_BYTES).digest()


def request_key(fleet: bytes) -> bytes:
    """The key that seals requests to agents and their replies."""
    return derived(fleet, "ctm agent requests")


def requester_name() -> str:
    """A sender name of this process's own: its freshness is kept apart from every other requester's."""
    return f"operator-{os.getpid()}-{secrets.token_hex(4)}"


def _aead(fleet: bytes):
    from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

    return ChaCha20Poly1305(derived(fleet, "ctm sealed payloads"))


def encrypt(fleet: bytes, plaintext: bytes, associated: str) -> bytes:
    nonce = secrets.token_bytes(NONCE_BYTES)
    return nonce + _aead(fleet).encrypt(nonce, plaintext, associated.encode())


def decrypt(fleet: bytes, sealed: bytes, associated: str) -> bytes | None:
    """The plaintext, or None: not sealed with this fleet key for `associated`."""
    from cryptography.exceptions import InvalidTag

    try:
        return _aead(fleet).decrypt(sealed[:NONCE_BYTES], sealed[NONCE_BYTES:], associated.encode())
    except (InvalidTag, ValueError):
        return None


def seal_run_key(fleet: bytes, run_key: bytes, agent: str, run: str, service: str) -> bytes:
    return encrypt(fleet, run_key, f"{agent}/{run}/{service}")


def open_run_key(fleet: bytes, sealed: bytes, agent: str, run: str, service: str) -> bytes:
    """The run key in `sealed`, or a FleetKeyError: not sealed with this fleet key, for this agent, run and service."""
    key = decrypt(fleet, sealed, f"{agent}/{run}/{service}")
    if key is None:
        raise FleetKeyError(f"the run key for the {service} of run {run} is not sealed for agent {agent} with "
                            "this fleet key")
    return key


def reply_associated(key_expr: str, counter: int) -> str:
    return f"{key_expr}\0{counter}"


Answer = list[tuple[str, bytes | None, str]]  # (reply key, payload, "") per reply, or (…, None, why) for a refusal


class RequestGuard:
    """An agent's memory of the requests it took (and what it answered), for as long as the window
    lasts: older ones are refused by the window."""

    def __init__(self) -> None:
        self.taken: dict[tuple[str, int], Answer] = {}

    def check(self, origin: Origin, now_ns: int) -> tuple[str, Answer | None]:
        """("", None): a new request, take it; ("", answer): taken already, answer so again; (why, None): refuse."""
        window = round(WINDOW_S * 1e9)
        self.taken = {taken: answer for taken, answer in self.taken.items() if taken[1] > now_ns - window}
        if abs(now_ns - origin.counter) > window:
            return (f"its time is {abs(now_ns - origin.counter) / 1e9:.0f} s from this agent's clock "
                    f"(at most {WINDOW_S:g}: a replay, or clocks apart)", None)
        return "", self.taken.get(tuple(origin))

    def remember(self, origin: Origin, answer: Answer) -> None:
        self.taken[tuple(origin)] = answer
