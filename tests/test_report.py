"""`ctm report`: one readable PNG per quantity with a subplot per joint, and report.md."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import pytest
from typer.testing import CliRunner

from ctm.common.scenario import load_scenario
from ctm.apps.pool import record_inproc
from ctm.cli import app
from ctm.runtime.log import read_log
from ctm.apps.report import QUANTITIES, labels_for, markdown_table, plot_metric

SHORT = ["duration=0.3", "steady_window=0.1"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("logs")
    for method in ("OB", "PM"):
        record_inproc(load_scenario("paper-2link", [*SHORT, f"control.method={method}"]), folder / f"{method}.mcap", method)
    return folder


def test_report_of_a_directory_writes_one_png_per_quantity_and_the_tables(logs: Path, tmp_path: Path) -> None:
    (logs / "junk.mcap").write_text("not a log")  # a foreign file in the folder: reported, the report still written
    result = CliRunner().invoke(app, ["report", str(logs), "--out", str(tmp_path)])
    (logs / "junk.mcap").unlink()
    assert result.exit_code == 2, result.output  # as `ctm evaluate`: not every file was read whole
    assert "junk.mcap: not an MCAP file" in result.stderr
    for quantity in QUANTITIES:
        image = mpimg.imread(tmp_path / f"{quantity.name}.png")
        height, width, _ = image.shape
        assert width >= 600 and height >= 500
        assert image[..., :3].std() > 0.05  # something is drawn, not a blank canvas
    report = (tmp_path / "report.md").read_text()
    assert "**RMS velocity-estimation error [rad/s]**" in report
    assert "| OB | OB |" in report and "| PM | PM |" in report
    assert "![u_psi](u_psi.png)" in report and "junk.mcap" in report


def test_labels_name_the_method_and_whatever_else_differs(logs: Path, tmp_path: Path) -> None:
    traces = [read_log(logs / "PM.mcap").trace, read_log(logs / "OB.mcap").trace]
    assert labels_for(traces, ["a", "b"]) == ["PM", "OB"]
    assert labels_for([traces[0], traces[0]], ["a", "b"]) == ["PM (a)", "PM (b)"]
    seeded = record_inproc(load_scenario("paper-2link", [*SHORT, "disturbance.seed=3", "sensors.seed=3"]),
                           tmp_path / "PM3.mcap", "pm3")
    assert labels_for([traces[0], read_log(seeded).trace], ["a", "b"]) == ["PM, seed=0", "PM, seed=3"]


def test_metric_plot_takes_categorical_list_and_numeric_grid_values(tmp_path: Path) -> None:
    rows = [{"disturbance.magnitude": mag, "control.lpsi": lpsi, "control.method": method, "seed": seed,
             "steady_state_error.j1": 0.01 * lpsi / 1e4 + seed * 1e-3, "steady_state_error.j2": 0.02}
            for mag in ([0.5, 0.1], [1.0, 0.2]) for lpsi in (1e4, 2e4) for method in ("PM", "OB") for seed in (0, 1)]
    for x, others in (("disturbance.magnitude", ["control.method", "control.lpsi"]),
                      ("control.lpsi", ["control.method", "disturbance.magnitude"])):
        path = plot_metric(rows, "steady_state_error", x, others, tmp_path / f"{x}.png")
        assert mpimg.imread(path).shape[1] >= 600


def test_markdown_table_aligns_numbers_right() -> None:
    assert markdown_table(["run", "joint 1"], [["a|b", "0.1 ± 0.2"]]).splitlines() == [
        "| run | joint 1 |", "| --- | ---: |", "| a\\|b | 0.1 ± 0.2 |"]
