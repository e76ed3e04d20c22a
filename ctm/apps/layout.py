"""`ctm layout`: the layout that opens a ctm log in Foxglove or Lichtblick on the paper's views.

The layout is the viewers' own JSON (what their Import layout reads: `configById`, the mosaic tree
`layout`, `userNodes`, …), filled in from the template ctm/apps/layout.json: per joint a tab with q_d
against q, the tracking error, the velocity estimate against the truth, the torques and u_ψ;
beside them the arm in 3D (ctm.runtime.views), the Events as a log and the last Event whole. The tracking
error q_d − q is no field of any message, so a user script of the layout computes it.
"""

from __future__ import annotations

import json
from importlib.resources import files
from pathlib import Path
from typing import Annotated, Optional

import typer

from ctm.runtime.log import LogError, read_log, topic
from ctm.runtime.output import fail
from ctm.runtime.views import VIEW_TOPICS

TEMPLATE: dict = json.loads(files("ctm.apps").joinpath("layout.json").read_text())
SCRIPT_PREFIX = "/studio_script/"  # where Foxglove Studio and Lichtblick publish a user script's output
DEFAULT_JOINTS = 2  # paper-2link's


def fill(node: object, fields: dict[str, str]) -> object:
    """`node` with every `{name}` of `fields` replaced, in keys and strings alike."""
    if isinstance(node, dict):
        return {fill(key, fields): fill(value, fields) for key, value in node.items()}
    if isinstance(node, list):
        return [fill(item, fields) for item in node]
    if isinstance(node, str):
        for name, value in fields.items():
            node = node.replace(f"{{{name}}}", value)
    return node


def path_topic(path: str) -> str:
    """The topic of a message path: `/telemetry.q_d[0]` → `/telemetry`."""
    return path.split(".", 1)[0]


def available(path: str, topics: set[str]) -> bool:
    return path_topic(path) in topics or path.startswith(SCRIPT_PREFIX)


def layout(joints: int, topics: set[str]) -> dict:
    """The layout for an arm of `joints` joints whose log has `topics`: its plots keep only the paths
    on topics there are (no truth, no truth velocity), and the actual pose is the truth's, else the State's."""
    fields = {"actual": topic("truth") if topic("truth") in topics else topic("state")}
    result = fill(TEMPLATE["layout"], fields)  # fill makes new dicts and lists: the template stays
    tabs = result["configById"]["Tab!joints"]["tabs"]
    for j in range(joints):
        numbered = fields | {"j": str(j), "joint": str(j + 1)}
        tabs.append(fill(TEMPLATE["joint_tab"], numbered))
        for panel, config in fill(TEMPLATE["joint_panels"], numbered).items():
            config["paths"] = [p for p in config["paths"] if available(p["value"], topics)]
            result["configById"][panel] = config
    return result


def log_topics(path: Path) -> tuple[int, set[str]]:
    """The joints of the run in a ctm log and the topics it has messages on (ctm's reader's counts;
    the views' topics are there in every log the recorder wrote)."""
    log = read_log(path)
    return log.trace.q.shape[1], {topic(kind) for kind, n in log.counts.items() if n} | set(VIEW_TOPICS)


def command(
    log: Annotated[Optional[Path], typer.Argument(
        help="a ctm log: the layout for its joints and topics", show_default=False)] = None,
    joints: Annotated[Optional[int], typer.Option(
        min=1, help=f"joints of the arm (default: the log's, else {DEFAULT_JOINTS})", show_default=False)] = None,
    truth: Annotated[bool, typer.Option(
        "--truth/--no-truth", help="without a log: whether the runs have ground truth (a simulator)")] = True,
    out: Annotated[Optional[Path], typer.Option(help="the layout file to write (default: print it)")] = None,
) -> None:
    """Write the Foxglove / Lichtblick layout for ctm logs: per joint q_d and q, tracking error,
    velocity estimate and truth, torque, u_ψ; the arm in 3D; the Events as a log.

    Open it with the viewer's Import layout, then open the MCAP. Exits 2 if LOG is not a ctm log."""
    topics = {topic(kind) for kind in ("state", "torque", "telemetry", "event")} | set(VIEW_TOPICS)
    topics |= {topic("truth")} if truth else set()
    if log is not None:
        try:
            found, topics = log_topics(log)
        except LogError as err:
            fail(str(err))
        joints = joints or found
    text = json.dumps(layout(joints or DEFAULT_JOINTS, topics), indent=1, ensure_ascii=False) + "\n"
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
