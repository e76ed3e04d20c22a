"""A Zenoh router for a ctm run spread over machines (zenoh-python runs one; nothing else to install).

    python deploy/router.py [CONFIG.json5] [--listen ENDPOINT ...]

CONFIG defaults to deploy/router.json5. Stops on SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import zenoh

from ctm.transport import zenoh_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", type=Path, default=Path(__file__).with_name("router.json5"))
    parser.add_argument("--listen", action="append", default=[], help="endpoint to listen on, repeatable")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # unwind the with-block: the session closes
    with zenoh.open(zenoh_config(listen=args.listen, file=args.config)):
        print(f"router up, listening on {args.listen or 'the endpoints of ' + str(args.config)}", flush=True)
        try:
            signal.pause()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
