"""Reading any supported recording into the time-ordered event stream of :mod:`io.events`.

Supported: our rosbag2 MCAP recordings (directory or bare ``.mcap``), ROS 2 bags of
``ti_mmwave_rospkg`` (sqlite3 ``.db3`` or MCAP), ROS 1 bags (``.bag``). Intact bags are read with
``rosbags.highlevel.AnyReader``; when that fails (no index, cut or corrupt file) MCAP and ROS 1
files are scanned record by record (:mod:`io.bag_stream`) and everything before the damage is kept.

Topics become sensors through the robot config (``radar.topic`` -> radar name, ``topics.*``) -- the
robot given, else the one recorded in the bag's ``/mmwave_slam/meta`` -- and an explicit
``topic_map`` ({topic: radar name | "wheel_speeds" | "ground_truth" | "odometry" | scan sensor}),
which wins. Unmapped topics are skipped and counted in ``Log.skipped``.

Times are seconds (float64) from ``header.stamp``, or from the bag's receive time when the stamp
is zero (the ti_mmwave_rospkg driver leaves it zero), so all events share one clock.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import yaml

from mmwave_slam.configs import ConfigError, validate
from mmwave_slam.configs.robot import Robot, load_robot
from mmwave_slam.io import ros_messages as rm
from mmwave_slam.io.bags import META_TOPIC, TF_STATIC_TOPIC, radar_topic
from mmwave_slam.io.events import Event

WHEEL, GROUND_TRUTH, ODOMETRY = "wheel_speeds", "ground_truth", "odometry"
DECODED_TYPES = {rm.POINTCLOUD2, rm.JOINT_STATE, rm.ODOMETRY, rm.LASER_SCAN, rm.TF_MESSAGE, rm.STRING}


class LogError(ValueError):
    """The log cannot be read at all (missing, not a supported format, unreadable header)."""


class LogTruncated(LogError):
    """The log is cut or corrupt part-way; the events before the damage were read."""

    def __init__(self, path: Path, read: int, total: int | None, t_reached: float, reason: str) -> None:
        self.path, self.read, self.total, self.t_reached, self.reason = path, read, total, t_reached, reason
        super().__init__(f"{path}: read {read} of {total if total is not None else '?'} messages, "
                         f"up to t={t_reached:.1f} s into the log, then: {reason}")


@dataclass
class Log:
    """An opened recording. ``events()`` yields its events sorted by time (s).

    Bags are streamed: every ``events()`` call reads the file again and decodes message by message
    (through a reorder buffer of ``reorder_s``), so a run holds only the events in flight. CARMEN
    logs (small, and not time-ordered in file order) are read into ``in_memory`` at open.
    ``event_list`` reads the whole log into ``in_memory`` on first use (for small logs and tests).

    ``counts``: messages per topic (from the bag's index, else from a scan at open); ``skipped``:
    of those, messages per topic not turned into events (unmapped topic or unsupported type);
    ``dropped``: points and messages removed, by reason (of the last full pass); ``extrinsics``:
    tf_static transforms, child frame -> 4 x 4 (parent ``tf_parent[child]`` <- child);
    ``total``: messages that decode to events, from the header (a progress total), None unknown;
    ``span_s``: (first, last) message time of the header, s; ``damage``: the :class:`LogTruncated`
    found (at open for a scanned file, else while streaming), raised by ``events()`` after the
    last good event unless the log was opened with ``recover=True``.
    """

    path: Path
    format: str
    metadata: dict[str, Any] = field(default_factory=dict)
    robot: Robot | None = None
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    tf_parent: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    damage: LogTruncated | None = None
    recover: bool = False
    total: int | None = None
    span_s: tuple[float, float] | None = None
    in_memory: list[Event] | None = field(default=None, repr=False)
    source: Callable[[Log, tuple[type, ...] | None], Iterator[Event]] | None = field(default=None, repr=False)

    @property
    def robot_name(self) -> str | None:
        """The robot recorded in the metadata, else the one the log was opened with."""
        return self.metadata.get("robot") or (self.robot.name if self.robot else None)

    @property
    def event_list(self) -> list[Event]:
        """Every event in memory (a bag is read once, on first use; streaming callers use ``events()``)."""
        if self.in_memory is None:
            self.in_memory = list(self.source(self, None)) if self.source is not None else []
        return self.in_memory

    @event_list.setter
    def event_list(self, events: list[Event]) -> None:
        self.in_memory = events

    @property
    def start_s(self) -> float:
        """Time of the first event (in memory), else of the first message in the header, s."""
        if self.in_memory is not None or self.span_s is None:
            return self.in_memory[0].t if self.in_memory else 0.0
        return self.span_s[0]

    @property
    def duration_s(self) -> float:
        """Time from the first to the last event (in memory), else message span of the header, s."""
        if self.in_memory is not None or self.span_s is None:
            return self.in_memory[-1].t - self.in_memory[0].t if self.in_memory else 0.0
        return self.span_s[1] - self.span_s[0]

    def events(self, kinds: tuple[type, ...] | None = None) -> Iterator[Event]:
        """The events (only those of ``kinds`` if given: a bag then decodes only their topics) in
        time order; then raises ``damage`` if any (unless ``recover``)."""
        if self.in_memory is not None or self.source is None:
            for event in self.in_memory or []:
                if kinds is None or isinstance(event, kinds):
                    yield event
        else:
            yield from self.source(self, kinds)
        if self.damage is not None and not self.recover:
            raise self.damage

    def has_events(self, kind: type) -> bool:
        """Whether the log has events of ``kind`` (from the topic counts for a bag: nothing is read)."""
        topic_kinds = getattr(self.source, "kinds", None)   # io.bag_source.BagSource: topic -> event type
        if self.in_memory is not None or topic_kinds is None:
            return any(isinstance(e, kind) for e in self.in_memory or [])
        return any(topic_kinds.get(t) is kind and n for t, n in self.counts.items())


# --- decoding to events ----------------------------------------------------------------------

def _robot_from_metadata(meta: Mapping[str, Any], warnings: list[str]) -> Robot | None:
    text = meta.get("robot_yaml")
    if isinstance(text, str):
        try:
            return validate(Robot, yaml.safe_load(text) or {}, "robot recorded in the bag metadata")
        except (ConfigError, yaml.YAMLError) as exc:
            warnings.append(f"robot YAML in the metadata is invalid ({exc}); trying the robot by name")
    if isinstance(meta.get("robot"), str):
        try:
            return load_robot(meta["robot"])
        except ConfigError as exc:
            warnings.append(f"robot '{meta['robot']}' of the metadata is unknown here: {exc}")
    return None


def parse_topic_map(items: list[str] | None) -> dict[str, str]:
    """``["/ti_mmwave/radar_scan_pcl=front", ...]`` (the CLI's ``--topic TOPIC=SENSOR``) -> dict."""
    out: dict[str, str] = {}
    for item in items or []:
        topic, sep, sensor = item.partition("=")
        if not sep or not topic.strip() or not sensor.strip():
            raise LogError(f"--topic '{item}': expected TOPIC=SENSOR, e.g. /ti_mmwave/radar_scan_pcl=front")
        out[topic.strip()] = sensor.strip()
    return out


def topic_map_for(robot: Robot | None, topic_map: Mapping[str, str] | None) -> dict[str, str]:
    """Topic -> sensor: the robot's radar and ``topics`` entries, overridden by ``topic_map``."""
    out: dict[str, str] = {}
    if robot is not None:
        out.update({radar_topic(robot, r.name): r.name for r in robot.radars})
        out.update({robot.topics.wheel_speeds: WHEEL, robot.topics.ground_truth: GROUND_TRUTH,
                    robot.topics.odometry: ODOMETRY})
    out.update(topic_map or {})
    return out


REORDER_S = 1.0  # s, time-order buffer of a bag stream: our recordings and ti_mmwave_rospkg bags are in
                 # receive-time order with header stamps at (or, stamp 0, equal to) receive time


def open_log(path: str | Path, robot: Robot | str | Path | None = None,
             topic_map: Mapping[str, str] | None = None, *, recover: bool = False,
             reorder_s: float = REORDER_S) -> Log:
    """Open the log at ``path`` (see the module doc): reads the header, the metadata and the static
    transforms; a bag's events are streamed by ``Log.events()``. Raises :class:`LogError` when
    nothing can be read; damage part-way is kept in ``Log.damage`` and raised by ``Log.events()``
    after the last good event unless ``recover``."""
    path = Path(path)
    from mmwave_slam.io import carmen  # CARMEN .clf/.log(.bz2/.gz): its own reader (robot default carmen_lidar)
    from mmwave_slam.io.bag_source import (BagSource, Decoder, Header, event_kind, header_indexed,
                                           header_prefix, locate)

    if path.is_file() and carmen.is_carmen_path(path):
        return carmen.read_carmen(path, robot, recover=recover)
    fmt, rpath, files, walker, indexed = locate(path)
    head, failed = Header(), None
    if indexed:
        try:
            header_indexed(rpath, head)
        except Exception as exc:  # noqa: BLE001 - rosbags raises many types on damaged files
            failed, indexed = f"{type(exc).__name__}: {exc}", False
            head = Header(total=head.total)
            if walker is not None:
                head.warnings.append(f"indexed read failed ({failed}); scanning records instead")
    counted = indexed
    if not indexed and walker is not None:
        try:
            counted = header_prefix(files, walker, head)
        except ValueError as exc:
            raise LogError(f"{path}: {exc}") from None
    log = Log(path=path, format=fmt, recover=recover, warnings=list(head.warnings), counts=dict(head.counts))
    if failed is not None and walker is None:
        log.damage = LogTruncated(path, 0, head.total, 0.0, f"rosbags stopped reading ({failed})")
        return log
    side = Decoder(log, {})
    for msg in (m for m in head.side if m.topic == META_TOPIC and m.msgtype == rm.STRING):
        try:
            log.metadata.update(json.loads(side.deserialize(msg).data))
        except Exception as exc:  # noqa: BLE001 - damaged metadata is reported, not fatal
            log.warnings.append(f"metadata message unreadable: {exc}")
    log.robot = load_robot(robot) if isinstance(robot, (str, Path)) else robot
    if log.robot is None and log.metadata:
        log.robot = _robot_from_metadata(log.metadata, log.warnings)
    mapping = topic_map_for(log.robot, topic_map)
    if counted:
        log.warnings += [f"topic '{t}' of the topic map is not in the log" for t in (topic_map or {}) if t not in log.counts]
    for msg in (m for m in head.side if m.topic == TF_STATIC_TOPIC):
        try:
            side.event(msg, side.deserialize(msg))
        except Exception as exc:  # noqa: BLE001 - damaged transforms are reported, not fatal
            log.warnings.append(f"tf_static message unreadable: {exc}")
    kinds = {t: event_kind(t, typ, mapping.get(t)) for t, typ in head.types.items()}
    skipped = {t: n for t, n in head.counts.items() if n and head.types.get(t) not in DECODED_TYPES}
    log.skipped = dict(skipped)
    log.total = sum(head.counts[t] for t, k in kinds.items() if k is not None) if counted else None
    log.span_s = (head.span_ns[0] / rm.NS_PER_S, head.span_ns[1] / rm.NS_PER_S) if head.span_ns else None
    log.source = BagSource(rpath, files, walker, indexed, mapping, kinds, skipped, counted, reorder_s, len(head.side))
    return log
