"""The `ctm` executable. `ctm arm` goes straight to its module, without importing the rest of ctm:
it must act within half a second of being typed, while an arm waits in its safe state; every other
command goes through ctm.cli."""

from __future__ import annotations

import sys


def main() -> None:
    if sys.argv[1:2] == ["arm"]:
        from ctm.apps.arm import main as arm

        raise SystemExit(arm(sys.argv[2:]))
    from ctm.cli import app

    app()


if __name__ == "__main__":  # `python -m ctm.entry arm …`: what the `ctm` executable runs, for tests and benchmarks
    main()
