"""A run's result is one typed Struct: what `ctm run --json` and `ctm evaluate --json` print
validates against the schema `ctm schema` exports, and reads back as the same RunResult."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from ctm.common.result import RunResult, from_json, schema


def ctm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ctm.cli", *args], capture_output=True, text=True, timeout=180)


def exported_schema() -> dict:
    out = ctm("schema")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)["result"]


@pytest.mark.processes
def test_ctm_run_and_evaluate_json_validate_against_the_exported_result_schema(tmp_path: Path) -> None:
    result_schema = exported_schema()
    assert result_schema == schema()
    run = ctm("run", "paper-2link", "--set", "duration=0.5", "--out", str(tmp_path), "--json")
    assert run.returncode == 0, run.stderr
    jsonschema.validate(json.loads(run.stdout), result_schema)
    ran = from_json(run.stdout)
    assert isinstance(ran, RunResult) and ran.outcome == "ok" and ran.gateway.missed == 0 and ran.rss_mb
    evaluated = ctm("evaluate", ran.mcap, "--json")
    jsonschema.validate(json.loads(evaluated.stdout), result_schema)
    # The log alone gives the run's figures; only what the launcher saw of the processes is not in it.
    assert from_json(evaluated.stdout) == ran.__class__(**{**{f: getattr(ran, f) for f in ran.__struct_fields__},
                                                          "rss_mb": {}, "cpu": {},
                                                          "ticks_per_s": None})


@pytest.mark.processes
def test_an_inproc_result_validates_too_and_has_no_log() -> None:
    run = ctm("run", "paper-2link", "--inproc", "--set", "duration=0.3", "--json")
    assert run.returncode == 0, run.stderr
    jsonschema.validate(json.loads(run.stdout), schema())
    assert from_json(run.stdout).mcap is None


def test_one_spelling_per_figure() -> None:
    """The gateway's counts appear once, under `gateway`, not again as top-level aliases."""
    properties = schema()["$defs"]["RunResult"]["properties"]
    assert "gateway" in properties
    assert not {"deadline_misses", "watchdog_trips", "max_consecutive_misses"} & set(properties)
