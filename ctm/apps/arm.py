"""`ctm arm RUN`: take a run's plant out of its safe state, proving the run's key.

It seals a query on `ctm/<run>/rearm` with the run's key and the wall-clock time as its counter
(common/auth.py), the payload saying who asks (`{"who": "user@host"}`), and takes only a reply
sealed by the plant with that counter: the tick it re-armed at, or why not (refused, not in the
safe state, the run over). It prints exactly that and exits 0 only when the plant re-armed.

It must act within half a second of being typed while an arm waits in its safe state, so it
imports nothing of ctm beyond the keys and the Zenoh config (the `ctm` executable and
`python -m ctm.cli` send `arm` here before importing the rest), and argparse instead of Typer.
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import socket
import sys
import time
from pathlib import Path

RETRY_S = 0.01  # a new session learns of the plant's queryable a moment after it connects: ask again this soon
# Replies came, none sealed with this key, for this long: the key is not the run's (a stranger's
# junk answers beside the plant's never end the wait, the plant's sealed one comes with them).
UNSEALED_S = 1.0
# Under SCHED_FIFO where allowed, below the realtime plant and controller (20): on a machine whose
# cores are busy, the request goes out and the answer is read without waiting for their turn.
ARM_PRIORITY = 10


def parser() -> argparse.ArgumentParser:
    parse = argparse.ArgumentParser(
        prog="ctm arm", description="Re-arm a run's plant after its watchdog tripped, proving the run's key. Exits 0 "
                                    "once re-armed, 1 if the plant did not re-arm or did not answer, 2 for bad input.")
    parse.add_argument("run", metavar="RUN", help="the run id whose plant should leave its safe state")
    parse.add_argument("--key-file", type=Path, default=os.environ.get("CTM_KEY_FILE"),
                       help="the run's key file (default: $CTM_KEY_FILE)")
    parse.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of the run, repeatable")
    parse.add_argument("--config", type=Path, help="Zenoh JSON5 config")
    parse.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the plant's answer")
    return parse


def who() -> str:
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = f"uid {os.getuid()}"
    return f"{user}@{socket.gethostname()} (ctm arm, pid {os.getpid()})"


def ask(session, run: str, key: bytes, timeout: float) -> tuple[dict | None, int]:
    """The plant's answer (None: none within `timeout` s) and how many replies failed their seal."""
    import zenoh

    from ctm.common.auth import Origin, seal, verify
    from ctm.common.keys import rearm_key

    channel, payload = rearm_key(run), json.dumps({"who": who()}).encode()
    deadline, unsealed, first_unsealed = time.monotonic() + timeout, 0, None
    while True:
        counter = time.time_ns()
        replies = session.get(channel, payload=payload, attachment=seal(key, channel, "arm", counter, payload),
                              target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                              timeout=max(deadline - time.monotonic(), 0.01))
        for reply in replies:
            if reply.ok is None:
                continue
            sample = reply.ok
            body = sample.payload.to_bytes()
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            if verify(key, channel, body, attachment) != Origin("plant", counter):
                unsealed += 1
                first_unsealed = first_unsealed or time.monotonic()
                continue
            return json.loads(body), unsealed
        now = time.monotonic()
        if now >= deadline or (first_unsealed is not None and now - first_unsealed > UNSEALED_S):
            return None, unsealed
        time.sleep(RETRY_S)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    from ctm.runtime.scheduling import realtime_priority

    with realtime_priority(ARM_PRIORITY):  # refused without the right: then at normal priority
        return rearm(args)


def rearm(args: argparse.Namespace) -> int:
    import zenoh

    from ctm.common.auth import RunKeyError
    from ctm.common.keys import KeyExprError, check_run_id
    from ctm.runtime.runkey import read_key
    from ctm.runtime.zconfig import zenoh_config

    try:
        check_run_id(args.run)
        if args.key_file is None:
            raise RunKeyError(f"ctm arm proves the key of run {args.run}: give --key-file FILE (or set CTM_KEY_FILE)")
        key = read_key(args.key_file, args.run)
        config = zenoh_config(args.connect, (), args.config)
    except (KeyExprError, RunKeyError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    with zenoh.open(config) as session:
        answer, unsealed = ask(session, args.run, key, args.timeout)
    if answer is None and unsealed:
        print(f"error: {args.run}: {unsealed} replies came, none sealed with the key in {args.key_file}: does it "
              "hold this run's key? (nothing was re-armed)", file=sys.stderr)
        return 1
    if answer is None:
        print(f"error: {args.run}: no plant of this run answered within {args.timeout:g} s: is the run "
              "still going, and does --connect reach it?", file=sys.stderr)
        return 1
    if answer.get("rearmed"):
        print(f"{args.run}: {answer.get('detail')}")
        return 0
    print(f"error: {args.run}: not re-armed: {answer.get('detail')}", file=sys.stderr)
    return 1
