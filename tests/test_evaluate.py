"""`ctm evaluate`: the metrics from the MCAP alone equal the run's; truncated and foreign files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from ctm.common.scenario import load_scenario
from ctm.apps.pool import record_inproc
from ctm.cli import app
from ctm.apps.evaluate import metric_tables
from ctm.common.result import GatewayCounts, RoundTrip
from results import a_result

SHORT = ["duration=0.3", "steady_window=0.1"]


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    scenario = load_scenario("paper-2link", [*SHORT, "control.method=PM"])
    return record_inproc(scenario, tmp_path_factory.mktemp("logs") / "pm.mcap", "pm")


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


@pytest.mark.processes
def test_evaluate_gives_exactly_what_a_distributed_run_printed(tmp_path: Path) -> None:
    ran = cli("run", "paper-2link", "--json", "--method", "PM", "--out", str(tmp_path), *(f"--set={s}" for s in SHORT))
    assert ran.exit_code == 0, ran.output
    run_metrics, = json_lines(ran.stdout)
    assert set(run_metrics.pop("rss_mb")) == {"plant", "controller", "recorder"}  # of the run, not its log
    assert set(run_metrics.pop("cpu")) == {"plant", "controller", "recorder"}
    run_metrics.pop("ticks_per_s", None)  # the plant's pace, as the launcher saw it
    evaluated = cli("evaluate", run_metrics["mcap"], "--json")
    assert evaluated.exit_code == 0, evaluated.output
    assert json_lines(evaluated.stdout) == [run_metrics]  # exact, "mcap" included


def test_in_process_log_gives_exactly_what_run_inproc_printed(log: Path) -> None:
    ran = cli("run", "paper-2link", "--inproc", "--json", "--method", "PM", *(f"--set={s}" for s in SHORT))
    run_metrics, = json_lines(ran.stdout)
    log_metrics, = json_lines(cli("evaluate", str(log), "--json").stdout)
    assert log_metrics.pop("mcap") == str(log)
    assert log_metrics == run_metrics  # the same trace, bit for bit


def test_steady_window_option_changes_only_the_steady_state_error(log: Path) -> None:
    default, = json_lines(cli("evaluate", str(log), "--json").stdout)
    wide, = json_lines(cli("evaluate", str(log), "--json", "--steady-window", "0.3").stdout)
    assert wide["steady_state_error"] != default["steady_state_error"]
    assert wide["rms_tracking_error"] == default["rms_tracking_error"]


def test_truncated_log_is_evaluated_up_to_its_last_chunk_with_a_warning(log: Path, tmp_path: Path) -> None:
    with open(log, "rb") as f:
        last = max(make_reader(f).get_summary().chunk_indexes, key=lambda index: index.chunk_start_offset)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])  # in its last chunk
    result = cli("evaluate", str(cut), "--json")
    assert result.exit_code == 3, result.output  # evaluated, and a run cut short is not ok
    metrics, = json_lines(result.stdout)
    assert 0 < metrics["steps"] < 300 and metrics["outcome"] == "aborted" and "truncated" in metrics["reason"]
    assert "truncated" in metrics["warning"] and f"read {metrics['steps']} ticks" in metrics["warning"]
    assert "warning:" in result.stderr and "truncated" in result.stderr


def foreign_mcap(path: Path) -> Path:
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("Other", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/camera", "json", schema)
        writer.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        writer.finish()
    return path


def test_bad_files_give_one_line_errors_exit_2_and_the_others_are_still_evaluated(log: Path, tmp_path: Path) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n")
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(log.read_bytes()[:40])  # cut before the run's metadata
    bad = [text, foreign_mcap(tmp_path / "foreign.mcap"), stub, tmp_path / "missing.mcap"]
    result = cli("evaluate", str(bad[0]), str(log), *map(str, bad[1:]), "--json")
    assert result.exit_code == 2
    assert len(json_lines(result.stdout)) == 1
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == len(bad) == len(result.stderr.splitlines())
    for path, reason in zip(bad, ("not an MCAP", "not a ctm run log", "truncated before", "no such file")):
        assert any(str(path) in e and reason in e for e in errors), (reason, errors)


def test_several_logs_give_one_table_per_metric_with_a_row_per_run(log: Path, tmp_path: Path) -> None:
    scenario = load_scenario("paper-2link", [*SHORT, "control.method=OB"])
    other = record_inproc(scenario, tmp_path / "ob.mcap", "ob")
    result = cli("evaluate", str(log), str(other))
    assert result.exit_code == 0, result.output
    for title in ("RMS tracking error [rad]", "steady-state error [rad]", "RMS velocity-estimation error [rad/s]"):
        assert title in result.stdout
    rows = [line for line in result.stdout.splitlines() if line.startswith("│ ")]
    assert sum(" pm " in r for r in rows) == sum(" ob " in r for r in rows) == 5


def test_realtime_runs_get_a_timing_table() -> None:
    base = {"rms_tracking_error": [0.1], "steady_state_error": None, "max_tracking_error": None, "rms_torque": [1.0]}
    lockstep = a_result(**base)
    realtime = a_result(**base, mode="realtime", gateway=GatewayCounts(missed=3),
                        rtt_us=RoundTrip(p50=101.4, p99=480.6, max=2000.0))
    tables = metric_tables([lockstep, realtime], ["lock", "rt"])
    assert [t[0] for t in tables] == ["RMS tracking error [rad]", "RMS torque [N·m]", "timing"]
    assert tables[-1][2] == [["lock", "PM", "0", "—", "—", "—"], ["rt", "PM", "3", "101", "481", "2000"]]
