"""The `ctm` executable. `ctm arm` goes straight to its module, without importing the rest of ctm:
it must act within half a second of being typed, while an arm waits in its safe state; every other
command goes through ctm.cli."""

from __future__ import annotations

import os
import sys


def main() -> None:
    # ctm's matrices are at most a few thousand rows by 48: on a small or busy machine a second BLAS
    # thread only waits for the first (a least-squares fit of `ctm identify`: 0.59 s against 0.07 s
    # with both cores loaded). Set before NumPy is imported; the services' forkserver does the same.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if sys.argv[1:2] == ["arm"]:
        from ctm.apps.arm import main as arm

        raise SystemExit(arm(sys.argv[2:]))
    from ctm.cli import app

    app()


if __name__ == "__main__":  # `python -m ctm.entry arm …`: what the `ctm` executable runs, for tests and benchmarks
    main()
