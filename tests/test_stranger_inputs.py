"""What a stranger types: each bad input is one line naming the field or file and the rule, exit 2,
before anything starts; nothing is left behind."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ctm.cli import app
from ctm.services.gateway import drives

def refused(*args: str, cwd: Path | None = None) -> str:
    """`ctm ARGS…` in this process: exit 2 with one line on stderr and no traceback; that line."""
    before = Path.cwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        result = CliRunner().invoke(app, list(args))
    finally:
        os.chdir(before)
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert "Traceback" not in result.output
    return lines[0]


def usage_refused(*args: str) -> str:
    """A command-line option out of its range: Typer's usage error (exit 2), naming the option."""
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    return " ".join(result.stderr.translate(str.maketrans("", "", "│╭╮╰╯─")).split())


def scenario_file(tmp_path: Path, name: str, data: bytes) -> str:
    path = tmp_path / name
    path.write_bytes(data)
    return str(path)


@pytest.mark.parametrize(("name", "data", "says"), [
    ("deep.toml", b"a = " + b"[" * 3000 + b"]" * 3000 + b"\n", "nested too deep"),
    ("utf16.toml", 'name = "x"\n'.encode("utf-16"), "not UTF-8 text"),
    ("binary.toml", bytes(range(256)) * 4, "not UTF-8 text"),
])
def test_a_file_that_is_not_a_scenario_is_named(tmp_path: Path, name: str, data: bytes, says: str) -> None:
    line = refused("run", scenario_file(tmp_path, name, data), "--inproc")
    assert name in line and says in line


def test_a_urdf_without_joints_is_named(tmp_path: Path) -> None:
    urdf = tmp_path / "stick.urdf"
    urdf.write_text('<robot name="stick"><link name="base"/></robot>')
    line = refused("run", "paper-2link", "--inproc", "--set", f"robot={urdf}")
    assert "stick.urdf" in line and "no movable joint" in line


@pytest.mark.parametrize(("sets", "says"), [
    (["trajectory.offset=[1, 2, 3]"], "trajectory.offset: expected 1 or 2 values (one per joint), got 3"),
    (["disturbance.kind=sinusoids", "disturbance.frequencies=[]"], "$.disturbance.frequencies"),
    (["plant.options.channel=can0"], "plant.options: drive pinocchio takes no options, got channel"),
    (["name=\"\""], "$.name"),
    (["duration=9999"], "9999000 ticks, about 1.6 GB of memory before tick 0 (set clock.allow_long=true"),
])
def test_a_scenario_field_that_cannot_work_is_named(sets: list[str], says: str) -> None:
    args = [arg for value in sets for arg in ("--set", value)]
    assert says in refused("run", "paper-2link", "--inproc", *args)


def test_a_port_out_of_range_is_refused() -> None:
    assert "Invalid value for '--live': Input should be less than or equal to 65535" in usage_refused(
        "run", "paper-2link", "--live", "70000")


def test_a_wait_that_is_not_a_number_of_seconds_is_refused() -> None:
    assert "--peer-timeout" in (said := usage_refused("serve", "plant", "paper-2link", "--run", "x", "--peer-timeout",
                                                      "nan")) and "nan: expected a finite number of seconds > 0" in said


def test_a_campaign_too_large_to_plan_says_how_large(tmp_path: Path) -> None:
    spec = tmp_path / "huge.toml"
    spec.write_text('base = "paper-2link"\nseeds = 100\n[grid]\n"control.wc" = '
                    f"{list(range(1, 1001))}\n")
    line = refused("campaign", str(spec), "--inproc")
    assert "100000 runs" in line and "split it" in line


DRIVE_MODULES = {
    "raises_base": ("raise KeyboardInterrupt('at import')", "KeyboardInterrupt: at import"),
    "exits": ("import sys\nsys.exit(0)", "SystemExit: 0"),
    "hangs": ("import time\nwhile True:\n    time.sleep(0.05)", "did not return within 0.5 s"),
    "breaks": ("from ctm.services.plant_sim.drive import PinocchioSimulator\n"
               "class Arm(PinocchioSimulator):\n"
               "    def __init__(self, scenario):\n        raise OSError('no such bus')",
               "drive 'breaks:Arm' failed in its constructor: OSError: no such bus"),
}


@pytest.mark.parametrize("module", ["raises_base", "exits", "hangs", "breaks"])
def test_a_drive_module_that_misbehaves_is_one_line(module: str, tmp_path: Path, monkeypatch) -> None:
    code, says = DRIVE_MODULES[module]
    (tmp_path / f"{module}.py").write_text(code + "\n")
    monkeypatch.setattr(drives, "IMPORT_TIMEOUT_S", 0.5)
    monkeypatch.syspath_prepend(str(tmp_path))
    line = refused("run", "paper-2link", "--inproc", "--set", "duration=0.1", "--drive", f"{module}:Arm", cwd=tmp_path)
    assert says in line


def test_a_class_that_is_not_a_drive_is_refused(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "plain.py").write_text("class Arm:\n    joints, torque_limit = ['a', 'b'], [1.0, 1.0]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    line = refused("run", "paper-2link", "--mode", "realtime", "--drive", "plain:Arm", cwd=tmp_path)
    assert "plain:Arm is not a Drive: subclass ctm.drive.Drive" in line


@pytest.mark.processes
def test_ctm_run_from_a_checkout_like_folder_uses_the_installed_ctm_and_the_users_drive(tmp_path: Path) -> None:
    """A folder named `ctm` (a clone of the project) or `common` where the command runs hides
    nothing; the user's own module there is still found."""
    for shadow in ("ctm", "common", "services"):
        (tmp_path / shadow).mkdir()
        (tmp_path / shadow / "__init__.py").write_text("raise ImportError('the shadow was imported')\n")
    (tmp_path / "mysim.py").write_text(textwrap.dedent("""\
        from ctm.drive import Drive
        from ctm.services.plant_sim.drive import PinocchioSimulator


        class Mine(PinocchioSimulator):
            description = "a user's simulator"
        """))
    script = shutil.which("ctm", path=str(Path(sys.executable).parent)) or shutil.which("ctm")
    assert script, "the ctm console script is installed beside this Python"
    out = subprocess.run([script, "run", "paper-2link", "--inproc", "--set", "duration=0.2", "--drive", "mysim:Mine"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "outcome: ok" in out.stdout and "shadow" not in out.stderr
