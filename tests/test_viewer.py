"""What a Foxglove-family viewer makes of a real log: one lockstep paper-2link run over Zenoh (the real
recorder), its MCAP read back with mcap's reader, its schemas parsed by Foxglove Studio's own parser
under node, its times, the arm's frames, the Events as log lines, and the layout `ctm layout` writes."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from ctm.common.messages import MESSAGES, Counts, Event
from ctm.common.robots import Robot, load_robot
from ctm.common.scenario import load_scenario
from ctm.apps.launch import run_distributed
from ctm.apps.layout import SCRIPT_PREFIX, path_topic
from ctm.runtime.log import channel_schemas
from ctm.runtime.views import FOXGLOVE_SCHEMAS, VIEW_TOPICS, log_line
from foxglove_family import foxglove_schemas, parse_channels, require_node, studio_parser

OWN_TOPICS = {f"/{kind}" for kind in MESSAGES}


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scenario = load_scenario("paper-2link", ["duration=2", "clock.mode=lockstep"])
    return Path(run_distributed(scenario, tmp_path_factory.mktemp("viewer"), progress=False).mcap)


@pytest.fixture(scope="module")
def channels(run: Path) -> list[dict]:
    """Each channel as a viewer gets it: its encodings, schema, and first message."""
    with open(run, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        first = {}
        for _, channel, message in reader.iter_messages():
            first.setdefault(channel.topic, message.data.decode())
    return [{"topic": c.topic, "messageEncoding": c.message_encoding, "schemaName": summary.schemas[c.schema_id].name,
             "schemaEncoding": summary.schemas[c.schema_id].encoding,
             "schema": summary.schemas[c.schema_id].data.decode(), "message": first.get(c.topic)}
            for c in summary.channels.values()]


@pytest.fixture(scope="module")
def messages(run: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every message of the log by topic: (log time, message)."""
    by_topic = defaultdict(list)
    with open(run, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            by_topic[channel.topic].append((message.log_time, json.loads(message.data)))
    return by_topic


@pytest.fixture(scope="session")
def cache(pytestconfig: pytest.Config) -> Path:
    return pytestconfig.cache.mkdir("foxglove-family")  # .pytest_cache/, which git ignores


def untyped(schema: dict, where: str = "$") -> list[str]:
    """Where a schema has a union (anyOf, oneOf), a property without a type, or an object without properties."""
    found = [f"{where}: {key}" for key in ("anyOf", "oneOf") if key in schema]
    if "type" not in schema:
        found.append(f"{where}: no type")
    if schema.get("type") == "object" and "properties" not in schema:
        found.append(f"{where}: an object without properties")
    for name, value in schema.get("properties", {}).items():
        found += untyped(value, f"{where}.{name}")
    if "items" in schema:
        found += untyped(schema["items"], f"{where}[]")
    return found


@pytest.mark.processes
def test_the_log_has_ctms_topics_and_the_viewers(channels: list[dict]) -> None:
    assert {c["topic"] for c in channels} == OWN_TOPICS | set(VIEW_TOPICS)
    assert all(c["messageEncoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in channels)
    assert {c["topic"]: c["schemaName"] for c in channels if c["topic"] in VIEW_TOPICS} == VIEW_TOPICS
    # what the live view registers is what the log has, byte for byte
    assert {c["topic"]: (c["schemaName"], c["schema"].encode()) for c in channels} == channel_schemas()


@pytest.mark.processes
def test_no_ctm_schema_has_a_union_or_an_untyped_property(channels: list[dict]) -> None:
    own = [c for c in channels if c["topic"] in OWN_TOPICS]
    assert len(own) == 5
    assert {c["topic"]: untyped(json.loads(c["schema"])) for c in own} == {c["topic"]: [] for c in own}
    # the check itself finds what msgspec would make of an optional field left alone
    assert untyped({"type": "object", "properties": {"dq": {"anyOf": [{"type": "array"}, {"type": "null"}]}}}) == [
        "$.dq: anyOf", "$.dq: no type"]


@pytest.mark.processes
@pytest.mark.viewer
def test_the_viewers_parser_accepts_every_topic_of_a_real_log(channels: list[dict], cache: Path) -> None:
    require_node()
    verdicts = parse_channels(studio_parser(cache), channels)
    assert {topic: v.get("error") for topic, v in verdicts.items()} == {c["topic"]: None for c in channels}
    assert {"q_d", "dq_hat", "u_psi", "tau"} <= set(verdicts["/telemetry"]["fields"])  # plottable by name
    assert "transforms" in verdicts["/tf/actual"]["fields"] and "entities" in verdicts["/arm/desired"]["fields"]


@pytest.mark.processes
@pytest.mark.viewer
def test_the_viewers_parser_refuses_what_the_viewer_would_drop(cache: Path) -> None:
    require_node()
    state = {"type": "object", "properties": {"seq": {"type": "integer"}}}
    refused = {
        "anyOf": {**state, "properties": {"dq": {"anyOf": [{"type": "array", "items": {"type": "number"}},
                                                           {"type": "null"}]}}},
        "untyped": {**state, "properties": {"counts": {"description": "no type"}}},
        "no properties": {**state, "properties": {"counts": {"type": "object"}}},
    }
    channels = [{"topic": name, "messageEncoding": "json", "schemaName": "State", "schemaEncoding": "jsonschema",
                 "schema": json.dumps(schema), "message": None} for name, schema in [("fine", state), *refused.items()]]
    verdicts = parse_channels(studio_parser(cache), channels)
    assert verdicts["fine"] == {"ok": True, "fields": ["seq"]}
    assert verdicts["anyOf"]["error"] == "Unsupported type undefined for dq"
    assert verdicts["untyped"]["error"] == "Unsupported type undefined for counts"
    assert not verdicts["no properties"]["ok"]  # Object.entries(undefined) throws


@pytest.mark.processes
@pytest.mark.viewer
def test_the_foxglove_schemas_are_the_viewers_own(cache: Path) -> None:
    require_node()
    assert foxglove_schemas(cache, sorted(FOXGLOVE_SCHEMAS)) == FOXGLOVE_SCHEMAS


@pytest.mark.processes
def test_every_view_message_is_valid_for_its_schema(messages: dict) -> None:
    for topic, name in VIEW_TOPICS.items():
        assert messages[topic], topic
        validator = jsonschema.Draft7Validator(FOXGLOVE_SCHEMAS[name])
        for _, message in messages[topic]:
            validator.validate(message)


@pytest.mark.processes
def test_truth_log_times_are_tick_0s_time_plus_k_periods(messages: dict) -> None:
    (start,) = [event for _, event in messages["/event"] if event["kind"] == "start"]
    period_ns = 1e9 / 1000.0
    truth = messages["/truth"]
    assert [m["seq"] for _, m in truth] == list(range(2000))
    offsets = [log_time - (start["wall_ns"] + m["seq"] * period_ns) for log_time, m in truth]
    assert max(abs(o) for o in offsets) <= 1000  # ns: within 1 µs
    ticks = defaultdict(set)  # every tick's messages share one log time
    for kind in ("state", "torque", "telemetry", "truth"):
        for log_time, m in messages[f"/{kind}"]:
            ticks[m["seq"]].add(log_time)
    for log_time, m in messages["/tf/actual"] + messages["/tf/desired"]:
        ticks[int(round((log_time - start["wall_ns"]) / period_ns))].add(log_time)
    assert len(ticks) == 2000 and all(len(times) == 1 for times in ticks.values())


@pytest.mark.processes
def test_the_frames_are_the_arms_forward_kinematics(messages: dict) -> None:
    robot = load_robot("two-link")
    truth = {log_time: m["q"] for log_time, m in messages["/truth"]}
    desired = {log_time: m["q_d"] for log_time, m in messages["/telemetry"]}
    for pose, source in (("actual", truth), ("desired", desired)):
        frames = messages[f"/tf/{pose}"]
        assert len(frames) == 2000 // 20  # 50 Hz
        for log_time, message in frames:
            assert_frames_compose(robot, pose, message["transforms"], np.array(source[log_time]))
        (_, links), *_ = messages[f"/arm/{pose}"]  # once a second, at ticks 0 and 1000
        assert [(e["id"], e["frame_id"]) for e in links["entities"]] == [(f"{pose}/1", f"{pose}/joint1"),
                                                                         (f"{pose}/2", f"{pose}/joint2")]


def assert_frames_compose(robot: Robot, pose: str, frames: list[dict], q: np.ndarray) -> None:
    """World → the last joint, composed from `frames` as a viewer composes the tree, is Pinocchio's."""
    transforms = {t["child_frame_id"]: t for t in frames}
    placement = pin.SE3.Identity()
    for name in robot.joint_names:
        t = transforms[f"{pose}/{name}"]
        rotation = pin.Quaternion(*(t["rotation"][k] for k in "wxyz")).matrix()
        placement = placement * pin.SE3(rotation, np.array([t["translation"][k] for k in "xyz"]))
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q)
    assert np.allclose(placement.homogeneous, data.oMi[robot.model.njoints - 1].homogeneous, atol=1e-12)


@pytest.mark.processes
def test_events_are_log_lines_leveled_by_kind(messages: dict) -> None:
    lines = [m for _, m in messages["/log"]]
    assert [(m["name"], m["level"], m["message"].split(" ")[0]) for m in lines] == [
        ("plant", 2, "start"), ("plant", 2, "end")]
    levels = {kind: log_line(Event(t=0.0, source="plant", kind=kind), 0)["level"]
              for kind in ("start", "end", "rearmed", "rejected", "forged", "watchdog", "aborted")}
    assert levels == {"start": 2, "end": 2, "rearmed": 2, "rejected": 3, "forged": 3, "watchdog": 4, "aborted": 4}
    ended = log_line(Event(t=1.0, source="plant", kind="end", detail="1000 ticks", seq=1000,
                           counts=Counts(clamped=12, late=3)), 1_500_000_000)
    assert ended["message"] == "end at tick 1000: 1000 ticks (clamped 12, late 3)"
    assert ended["timestamp"] == {"sec": 1, "nsec": 500_000_000}


def referenced_topics(layout: dict) -> tuple[set[str], set[str]]:
    """The topics a layout's panels read, and those its user scripts read and make."""
    read = set()
    for panel, config in layout["configById"].items():
        read |= {path_topic(p["value"]) for p in config.get("paths", [])}
        read |= set(config.get("topics", {})) | {config[k] for k in ("topicToRender", "topicPath") if k in config}
    scripts = [node["sourceCode"] for node in layout["userNodes"].values()]
    inputs = {t for code in scripts for t in json.loads(re.search(r"inputs = (\[.*?\]);", code)[1])}
    outputs = {re.search(r'output = "(.*?)";', code)[1] for code in scripts}
    return read, inputs | outputs


@pytest.mark.processes
def test_ctm_layout_names_the_logs_topics(run: Path, channels: list[dict], tmp_path: Path) -> None:
    out = tmp_path / "ctm.json"
    subprocess.run([sys.executable, "-c", "from ctm.cli import app; app()", "layout", "--out", str(out)], check=True)
    layout = json.loads(out.read_text())
    in_log = {c["topic"] for c in channels}
    read, scripted = referenced_topics(layout)
    outputs = {t for t in scripted if t.startswith(SCRIPT_PREFIX)}
    assert read - outputs <= in_log and scripted - outputs <= in_log
    assert {"/telemetry", "/truth", "/arm/actual", "/arm/desired", "/log", "/event"} <= read and outputs == {"/studio_script/tracking_error"}
    tabs = layout["configById"]["Tab!joints"]["tabs"]
    assert [tab["title"] for tab in tabs] == ["joint 1", "joint 2"]
    panels = set(layout["configById"])
    assert all(re.findall(r'"(\w+![\w-]+)"', json.dumps(tab["layout"])) and
               set(re.findall(r'"(\w+![\w-]+)"', json.dumps(tab["layout"]))) <= panels for tab in tabs)
    # from the log itself the same; and from a run without truth, the State's q and no truth path
    from_log = tmp_path / "from-log.json"
    subprocess.run([sys.executable, "-c", "from ctm.cli import app; app()", "layout", str(run), "--out", str(from_log)],
                   check=True)
    assert json.loads(from_log.read_text()) == layout
    no_truth = json.loads(subprocess.run([sys.executable, "-c", "from ctm.cli import app; app()", "layout",
                                          "--joints", "6", "--no-truth"], check=True, capture_output=True).stdout)
    read, scripted = referenced_topics(no_truth)
    assert "/truth" not in read | scripted and "/state" in read | scripted
    assert len(no_truth["configById"]["Tab!joints"]["tabs"]) == 6
