"""A screenshot of a ctm log in a real viewer, for the README: Foxglove Studio's web app (the
open-source ancestor of Lichtblick, built, from npm) in headless Chromium, with `ctm layout`'s layout.

    python tools/viewer/screenshot.py [--log LOG.mcap] [--at SECONDS] [--out docs/viewer.png]

Without --log it makes one: `ctm run paper-2link` (lockstep, over Zenoh, the real recorder). Needs
node and npm (the npm packages pinned in package-lock.json beside this file, and @foxglove/studio-base,
are fetched once) and Debian's chromium at /usr/bin/chromium (`apt-get install chromium`).
It is a tool, not a test: what it shows is for a person to look at.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import tempfile
from pathlib import Path

from PIL import Image

from ctm.common.scenario import load_scenario
from ctm.apps.launch import run_distributed
from ctm.apps.layout import layout, log_topics
from ctm.runtime.log import read_log

HERE = Path(__file__).resolve().parent
COLOURS = 96  # a palette PNG of the screenshot: a fifth of its size, no visible loss on flat UI colours


def rfc3339(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.timezone.utc).isoformat().replace("+00:00", "Z")


def tick0_ns(log: Path) -> int:
    """Tick 0's wall-clock time, from the plant's start Event: the log's time origin."""
    return next(e["wall_ns"] for e in read_log(log).events if e["kind"] == "start")


def shoot(log: Path, at_s: float, out: Path, scratch: Path) -> None:
    layout_file = scratch / "layout.json"
    layout_file.write_text(json.dumps(layout(*log_topics(log))))
    if not (HERE / "node_modules").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=HERE, check=True)
    shot = scratch / "shot.png"
    subprocess.run(["node", str(HERE / "screenshot.mjs"), str(log), str(layout_file), str(shot),
                    rfc3339(tick0_ns(log) + round(at_s * 1e9))], check=True)
    Image.open(shot).convert("RGB").quantize(COLOURS).save(out, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--log", type=Path, help="a ctm log (default: run paper-2link for one)")
    parser.add_argument("--at", type=float, default=1.2, help="the time shown [s from tick 0]: the arm on its way")
    parser.add_argument("--out", type=Path, default=Path("docs/viewer.png"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="ctm-viewer-") as scratch:
        log = args.log or Path(run_distributed(load_scenario("paper-2link"), Path(scratch), progress=False)["mcap"])
        shoot(log, args.at, args.out, Path(scratch))
    print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
