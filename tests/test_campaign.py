"""`ctm campaign`: grids, errors that name the field, failures recorded, interrupted and resumed."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctm.apps.campaign import CampaignError, builtin_campaigns, load_campaign
from ctm.cli import app
from ctm.runtime.log import LogError, read_log

SMALL = """
base = "paper-2link"
seeds = 2
[set]
duration = 0.3
steady_window = 0.1
[grid]
"control.method" = ["OB", "PM"]
control.lpsi = [21600.0, 1e9]   # 1e9: PM fails the stability check, OB does not use it
[[plot]]
metric = "rms_tracking_error"
x = "control.method"
"""


def write(tmp_path: Path, text: str, name: str = "small.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def complete(path: Path) -> bool:
    try:
        return read_log(path).complete
    except LogError:
        return False


MCAP_MAGIC = b"\x89MCAP0\r\n"


def finished(path: Path) -> bool:
    """Whether an MCAP has been finished (it ends with the magic): cheap enough to poll, where
    reading every log back took seconds a round under load and let the campaign run out."""
    try:
        with open(path, "rb") as f:
            f.seek(-len(MCAP_MAGIC), 2)
            return f.read() == MCAP_MAGIC
    except OSError:  # shorter than the magic, or gone
        return False


def test_grid_times_seeds_makes_one_run_each_with_the_overrides_applied(tmp_path: Path) -> None:
    campaign = load_campaign(str(write(tmp_path, SMALL)))
    assert len(campaign.runs) == 2 * 2 * 2 and len({r.run_id for r in campaign.runs}) == 8
    run = campaign.runs[-1]
    assert run.values == {"control.method": "PM", "control.lpsi": 1e9, "seed": 1}
    assert (run.scenario.control.method, run.scenario.control.lpsi, run.scenario.duration) == ("PM", 1e9, 0.3)
    assert run.scenario.disturbance.seed == run.scenario.sensors.seed == 1
    assert load_campaign(str(write(tmp_path, SMALL)), seeds=3).runs[-1].values["seed"] == 2


@pytest.mark.parametrize("text, field", [
    ('base = "paper-2link"\ngrids = {}', "grids"),
    ('base = "paper-2link"\n[grid]\n"control.method" = "PM"', "grid.control.method"),
    ('base = "paper-2link"\n[grid]\n"control.wcc" = [1.0]', "wcc"),
    ('base = "paper-2link"\n[grid]\n"control.method" = ["PM", "XX"]', "grid.control.method = 'XX'"),
    ('base = "paper-2link"\nseeds = 0', "seeds"),
    ('base = "no-such-scenario"', "no-such-scenario"),
    ('base = "paper-2link"\n[grid]\n"control.method" = ["PM"]\n[[plot]]\nmetric = "rms"\nx = "control.method"',
     "plot.metric"),
    ('base = "paper-2link"\n[grid]\n"control.method" = ["PM"]\n[[plot]]\nmetric = "rms_torque"\nx = "seed"', "plot.x"),
])
def test_invalid_campaign_files_name_the_field(tmp_path: Path, text: str, field: str) -> None:
    with pytest.raises(CampaignError, match=field.replace(".", r"\.").replace("'", ".")):
        load_campaign(str(write(tmp_path, text)))
    result = CliRunner().invoke(app, ["campaign", str(tmp_path / "small.toml")])
    assert result.exit_code == 2 and result.stderr.startswith("error:") and field.split(" ")[0] in result.stderr


def test_builtin_campaigns_load_and_the_disturbance_sweep_has_40_runs_or_more() -> None:
    assert "paper-disturbances" in builtin_campaigns()
    for name in builtin_campaigns():
        load_campaign(name)
    sweep = load_campaign("paper-disturbances")
    assert len(sweep.runs) >= 40 and {r.scenario.robot for r in sweep.runs} == {"two-link"}


@pytest.mark.processes
def test_interrupted_campaign_resumes_skipping_complete_runs_and_records_failures(tmp_path: Path) -> None:
    # Runs of 2 s (~0.4 s each in process), and a poll that only looks at the files' ends: between
    # the 2nd and the 6th there is time to interrupt even when both cores are busy.
    spec, out = write(tmp_path, SMALL.replace("duration = 0.3", "duration = 2.0")), tmp_path / "out"
    command = [sys.executable, "-m", "ctm.cli", "campaign", str(spec), "--inproc", "--workers", "1", "--out", str(out)]
    # Killed as a whole (process group, SIGKILL): no chance to tidy up, as after a crash.
    first = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while sum(finished(p) for p in (out / "runs").glob("*.mcap")) < 2 and time.monotonic() < deadline:
        assert first.poll() is None, "the campaign finished before it could be interrupted"
        time.sleep(0.05)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    done = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.mcap") if complete(p)}
    assert 2 <= len(done) < 6 and not (out / "results.csv").exists()

    second = CliRunner().invoke(app, ["campaign", str(spec), "--inproc", "--workers", "2", "--out", str(out)])
    assert second.exit_code == 1, second.output  # some runs failed
    assert f"{len(done)} reused" in second.stderr
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())  # not run again
    rows = read_csv(out / "results.csv")
    assert len(rows) == 8
    statuses = {r["run_id"]: r["status"] for r in rows}
    assert sorted(statuses[p.stem] for p in done) == ["reused"] * len(done)
    failed = [r for r in rows if r["status"] == "failed"]
    assert [(r["control.method"], r["control.lpsi"]) for r in failed] == [("PM", "1000000000.0")] * 2
    assert all("stability check" in r["error"] and r["rms_tracking_error.j1"] == "" for r in failed)
    ok = [r for r in rows if r["status"] in ("done", "reused")]
    assert len(ok) == 6 and all(float(r["rms_tracking_error.j2"]) > 0 for r in ok)
    summary = (out / "summary.md").read_text()
    assert "## Failures" in summary and "6 done" not in summary and "2 failed" in summary
    assert "| OB | 21600.0 | 2 |" in summary and " ± " in summary
    assert (out / "rms_tracking_error-vs-method.png").stat().st_size > 10_000

    third = CliRunner().invoke(app, ["campaign", str(spec), "--inproc", "--out", str(out)])
    assert "6 reused" in third.stderr and "2 failed" in third.stderr  # failed runs are retried, complete ones not


@pytest.mark.processes
def test_campaign_runs_over_zenoh_by_default(tmp_path: Path) -> None:
    spec = write(tmp_path, SMALL.replace("seeds = 2", "").replace("control.lpsi = [21600.0, 1e9]", ""))
    result = CliRunner().invoke(app, ["campaign", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert [r["status"] for r in rows] == ["done", "done"] and all(complete(Path(r["mcap"])) for r in rows)
