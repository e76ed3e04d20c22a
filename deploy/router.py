"""A Zenoh router for a ctm run spread over machines (zenoh-python runs one; nothing else to install).

    python deploy/router.py [CONFIG.json5] [--listen ENDPOINT ...] [--rt-priority N]

CONFIG defaults to deploy/router.json5. Stops on SIGTERM or Ctrl-C. A realtime run's every message
passes through it, so it runs under SCHED_FIFO like the plant and the controller (a router at
normal priority, starved by them on a small machine, turned 1 % deadline misses into 17 %).
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import zenoh

from ctm.runtime.scheduling import RT_PRIORITY, realtime_priority
from ctm.runtime.transport import zenoh_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", type=Path, default=Path(__file__).with_name("router.json5"))
    parser.add_argument("--listen", action="append", default=[], help="endpoint to listen on, repeatable")
    parser.add_argument("--rt-priority", type=int, default=RT_PRIORITY, help="SCHED_FIFO priority (0: normal)")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # unwind the with-block: the session closes
    with realtime_priority(args.rt_priority) as refused, zenoh.open(zenoh_config(listen=args.listen, file=args.config)):
        if refused:
            print(f"router: SCHED_FIFO refused ({refused}): normal priority", file=sys.stderr)
        print(f"router up, listening on {args.listen or 'the endpoints of ' + str(args.config)}", flush=True)
        try:
            signal.pause()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
