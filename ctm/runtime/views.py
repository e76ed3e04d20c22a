"""What a viewer shows beside the run's own channels: the arm in 3D and the Events as log lines.

Foxglove-family viewers (Foxglove, Lichtblick) draw `foxglove.FrameTransforms` and
`foxglove.SceneUpdate` in their 3D panel and list `foxglove.Log` in their log panel. The log
writer derives them from the run's messages as it writes them (in the recorder, off the loop's
path): the link frames of the actual pose (from Truth, or State where the drive has no ground
truth) and of the desired pose (Telemetry.q_d) by Pinocchio's forward kinematics of the
scenario's robot, decimated to VIEW_RATE; the links as lines between the joint frames, fixed in
those frames, so sent only once a second (for a viewer that joins a live run late); every Event
as a log line, its level by its kind.

The JSON Schemas are the viewers' own, from the npm package @foxglove/schemas (foxglove-sdk's
Python package ships only their protobuf form), kept in foxglove_schemas.json beside this file;
tests/test_viewer.py checks them against the package.
"""

from __future__ import annotations

import json
from importlib.resources import files
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from ctm.common.messages import Event

if TYPE_CHECKING:
    from ctm.common.robots import Robot
    from ctm.common.scenario import Scenario

FOXGLOVE_SCHEMAS: dict[str, dict] = json.loads(files("ctm.runtime").joinpath("foxglove_schemas.json").read_text())["schemas"]
VIEW_RATE = 50.0  # [Hz] frames for the 3D panel: smooth to the eye, 1/20 of the loop's messages at 1 kHz
WORLD = "world"  # the robot's base frame, shared by both poses
# Each pose's links: RGBA and line width [m]; the desired pose a wider translucent ghost round the actual one.
POSES = {"actual": ((0.15, 0.35, 0.85, 1.0), 0.02), "desired": ((1.0, 0.55, 0.1, 0.45), 0.04)}
# A topic per pose: a viewer that seeks shows the last message of each topic, and the actual pose
# goes on without the desired one (a controller gone, the drive held in its safe state).
VIEW_TOPICS = {**{f"/tf/{pose}": "foxglove.FrameTransforms" for pose in POSES},
               **{f"/arm/{pose}": "foxglove.SceneUpdate" for pose in POSES}, "/log": "foxglove.Log"}
# foxglove.LogLevel's names and values, as the schema gives them
LEVEL = {alt["title"]: alt["const"] for alt in FOXGLOVE_SCHEMAS["foxglove.Log"]["properties"]["level"]["oneOf"]}
# What an operator must look at is an ERROR, what the run survived a WARNING, the rest INFO.
LEVEL_OF_KIND = {"watchdog": "ERROR", "aborted": "ERROR", "rejected": "WARNING", "forged": "WARNING"}


def view_schema(topic: str) -> tuple[str, bytes]:
    """The schema name and JSON Schema bytes a view topic registers."""
    name = VIEW_TOPICS[topic]
    return name, json.dumps(FOXGLOVE_SCHEMAS[name]).encode()


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def log_line(event: Event, log_time_ns: int) -> dict:
    """An Event as a `foxglove.Log`: its kind, tick, detail and what the plant counted."""
    counted = ", ".join(f"{name} {n}" for name, n in msgspec.structs.asdict(event.counts).items() if n)
    tick = f" at tick {event.seq}" if event.seq >= 0 else ""
    text = f"{event.kind}{tick}: {event.detail}" + (f" ({counted})" if counted else "")
    return {"timestamp": stamp(log_time_ns), "level": LEVEL[LEVEL_OF_KIND.get(event.kind, "INFO")],
            "message": text, "name": event.source, "file": "", "line": 0}


def _vector(v: np.ndarray) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
EMPTY_ENTITY = {key: [] for key in ("metadata", "arrows", "cubes", "spheres", "cylinders", "lines", "triangles",
                                     "texts", "models")}
LINE_LIST = 2  # foxglove.LineType: segments 0-1, 2-3, …


class Arm:
    """The scenario's robot as frames and lines: one frame per joint, child of its parent joint's."""

    def __init__(self, robot: Robot) -> None:
        import pinocchio as pin  # the kinematics, loaded by whoever writes views, not by `ctm` itself

        self.pin, self.model = pin, robot.model
        self.data = self.model.createData()
        self.names = [WORLD, *robot.joint_names]
        self.segments = [self._segments(i) for i in range(self.model.njoints)]

    def frame(self, pose: str, joint: int) -> str:
        return WORLD if joint == 0 else f"{pose}/{self.names[joint]}"

    def _segments(self, joint: int) -> list[np.ndarray]:
        """The link after `joint`, in its frame: a line to each child joint; a last link, which has
        none, to the farthest point the model knows of it (a URDF frame on it, or its centre of mass)."""
        model = self.model
        children = [c for c in range(1, model.njoints) if model.parents[c] == joint]
        if children:
            ends = [model.jointPlacements[c].translation for c in children]
        else:
            known = [f.placement.translation for f in model.frames if f.parentJoint == joint]
            ends = [max([*known, model.inertias[joint].lever], key=np.linalg.norm)]
        return [point for end in ends for point in (np.zeros(3), end)]

    def transforms(self, pose: str, q: list[float], log_time_ns: int) -> dict:
        """A `foxglove.FrameTransforms` of every joint frame of `pose` at joint positions `q`."""
        self.pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return {"transforms": [self._transform(pose, joint, log_time_ns) for joint in range(1, self.model.njoints)]}

    def _transform(self, pose: str, joint: int, log_time_ns: int) -> dict:
        local = self.data.liMi[joint]  # the joint's frame in its parent's
        rotation = self.pin.Quaternion(local.rotation)
        return {"timestamp": stamp(log_time_ns), "parent_frame_id": self.frame(pose, self.model.parents[joint]),
                "child_frame_id": self.frame(pose, joint), "translation": _vector(local.translation),
                "rotation": {"x": rotation.x, "y": rotation.y, "z": rotation.z, "w": rotation.w}}

    def scene(self, pose: str, log_time_ns: int) -> dict:
        """A `foxglove.SceneUpdate` drawing `pose`'s links: a line list and a sphere at each joint,
        locked to the joint's frame, so that they move with the transforms."""
        (r, g, b, a), width = POSES[pose]
        color = {"r": r, "g": g, "b": b, "a": a}
        entities = [{**EMPTY_ENTITY, "timestamp": stamp(log_time_ns), "frame_id": self.frame(pose, joint),
                     "id": f"{pose}/{joint}", "lifetime": stamp(0), "frame_locked": True,
                     "lines": [{"type": LINE_LIST, "pose": IDENTITY, "thickness": width, "scale_invariant": False,
                                "points": [_vector(p) for p in self.segments[joint]], "color": color,
                                "colors": [], "indices": []}],
                     "spheres": [{"pose": IDENTITY, "size": _vector(np.full(3, 2 * width)), "color": color}]}
                    for joint in range(1, self.model.njoints)]
        return {"deletions": [], "entities": entities}


class Views:
    """The view messages of each message the log gets: (topic, JSON-ready message) pairs."""

    def __init__(self, scenario: Scenario, robot: Robot | None = None) -> None:
        from ctm.common.setup import robot_of

        self.arm = Arm(robot_of(scenario) if robot is None else robot)
        self.every = max(1, round(scenario.clock.rate / VIEW_RATE))
        self.scene_every = max(1, round(scenario.clock.rate))  # once a second
        self.actual = "truth"  # where the actual pose comes from, until a start Event says the run has no Truth

    def of(self, kind: str, message: msgspec.Struct, log_time_ns: int) -> list[tuple[str, dict]]:
        if kind == "event":
            if message.kind == "start" and message.channels:
                self.actual = "truth" if "truth" in message.channels else "state"
            return [("/log", log_line(message, log_time_ns))]
        poses = {self.actual: "actual", "telemetry": "desired"}
        if kind not in poses or message.seq % self.every:
            return []
        pose = poses[kind]
        q = message.q_d if kind == "telemetry" else message.q
        views = [(f"/tf/{pose}", self.arm.transforms(pose, q, log_time_ns))]
        if message.seq % self.scene_every == 0:
            views.append((f"/arm/{pose}", self.arm.scene(pose, log_time_ns)))
        return views
