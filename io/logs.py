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
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import yaml

from mmwave_slam.configs import ConfigError, validate
from mmwave_slam.configs.robot import Robot, load_robot
from mmwave_slam.io import ros_messages as rm
from mmwave_slam.io.bag_stream import (MCAP_MAGIC, ROS1_MAGIC, RawMessage, StreamDamage, StreamEnd, mcap_summary,
                                       stream_mcap, stream_rosbag1)
from mmwave_slam.io.bags import META_TOPIC, SCAN_TOPIC, TF_STATIC_TOPIC, TYPESTORE, radar_topic
from mmwave_slam.io.events import Event, GroundTruthPose, LaserScan, OdometryPose, RadarFrame, WheelSpeeds, reorder
from mmwave_slam.io.pointcloud2 import PointCloudError, decode_pointcloud2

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
        if self.in_memory is not None or not isinstance(self.source, _BagSource):
            return any(isinstance(e, kind) for e in self.in_memory or [])
        return any(self.source.kinds.get(t) is kind and n for t, n in self.counts.items())


# --- the header: what a log says before its events are decoded -------------------------------

SIDE_TOPICS = (META_TOPIC, TF_STATIC_TOPIC)   # read at open: the run needs them before the first event


@dataclass
class _Header:
    types: dict[str, str] = field(default_factory=dict)   # topic -> message type (ROS 2 style)
    counts: Counter = field(default_factory=Counter)
    total: int | None = None                               # all messages, from the index
    span_ns: tuple[int, int] | None = None
    side: list[RawMessage] = field(default_factory=list)   # metadata and tf_static messages
    warnings: list[str] = field(default_factory=list)


def _header_indexed(path: Path, head: _Header) -> None:
    """Fill ``head`` from rosbags' index (types, counts, span) and read the side topics."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        for conn in reader.connections:
            head.types[conn.topic] = conn.msgtype
            head.counts[conn.topic] += conn.msgcount
        head.total = reader.message_count
        if head.total:
            head.span_ns = (int(reader.start_time), int(reader.end_time))
        side = [c for c in reader.connections if c.topic in SIDE_TOPICS and c.msgtype in DECODED_TYPES]
        for conn, t_ns, data in reader.messages(connections=side):
            head.side.append(RawMessage(conn.topic, conn.msgtype, int(t_ns), bytes(data), ros1=not reader.is2))


def _header_prefix(files: list[Path], walker: Walker, head: _Header) -> bool:
    """Fill ``head`` without an index: the MCAP summaries (counts, span; None when a file has none)
    and the side messages that open the first file (our recorder writes them first). Whether the
    counts are complete."""
    if walker is stream_mcap:
        sums = [mcap_summary(f) for f in files]
        if sums and all(sums):
            for sm in sums:
                head.counts.update(sm.counts)
                head.types.update(sm.types)
            head.total = sum(sm.total for sm in sums)
            head.span_ns = (min(sm.start_ns for sm in sums), max(sm.end_ns for sm in sums))
    try:
        for msg in walker(files[0]) if files else ():
            if msg.topic not in SIDE_TOPICS:
                break
            if msg.msgtype in DECODED_TYPES:  # a copy, not a view of the file's bytes
                head.side.append(RawMessage(msg.topic, msg.msgtype, msg.log_time_ns, bytes(msg.data), msg.ros1))
    except (StreamEnd, StreamDamage):
        pass  # found again, and reported, by the streaming pass
    return bool(head.counts)


def _sniff(path: Path) -> bytes:
    with path.open("rb") as fh:
        return fh.read(len(ROS1_MAGIC))


Walker = Callable[[Path], Iterator[RawMessage]]


def _locate(path: Path) -> tuple[str, Path, list[Path], Walker | None, bool]:
    """(format name, path for rosbags, files to walk, record walker or None, rosbags can read it)."""
    if not path.exists():
        raise LogError(f"{path}: no such file or directory")
    if path.is_file() and path.suffix == ".db3":
        path = path.parent
    if path.is_dir():
        mcaps = sorted(path.glob("*.mcap"))
        indexed = (path / "metadata.yaml").is_file()
        if not indexed and not mcaps:
            raise LogError(f"{path}: not a rosbag2 directory (no metadata.yaml, no .mcap file)")
        return "rosbag2", path, mcaps, stream_mcap if mcaps else None, indexed
    magic = _sniff(path)
    if magic.startswith(MCAP_MAGIC):
        return "mcap", path, [path], stream_mcap, False
    if magic == ROS1_MAGIC:
        return "rosbag1", path, [path], stream_rosbag1, path.suffix == ".bag"
    raise LogError(f"{path}: not a supported log (expected a ROS 1 .bag, an MCAP file or a rosbag2 "
                   f"directory; the file starts with {magic[:8]!r})")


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


class _Decoder:
    def __init__(self, log: Log, mapping: dict[str, str]) -> None:
        self.log, self.mapping = log, mapping
        self.ts2, self._ts1 = rm.typestore(TYPESTORE), None

    @property
    def ts1(self) -> Any:
        """The ROS 1 typestore, built on the first ROS 1 message (a ROS 2 log never needs it)."""
        if self._ts1 is None:
            from rosbags.typesys import Stores

            self._ts1 = rm.typestore(Stores.ROS1_NOETIC)
        return self._ts1

    def deserialize(self, raw: RawMessage) -> Any:
        if raw.ros1:
            return self.ts1.deserialize_ros1(raw.data, raw.msgtype)
        return self.ts2.deserialize_cdr(raw.data, raw.msgtype)

    def drop(self, reason: str, n: int = 1) -> None:
        self.log.dropped[reason] = self.log.dropped.get(reason, 0) + n

    def event(self, raw: RawMessage, msg: Any) -> Event | None:
        """The event of one deserialized message, or None (skipped/dropped, counted)."""
        topic, typ, sensor = raw.topic, raw.msgtype, self.mapping.get(raw.topic)
        header = getattr(msg, "header", None)
        ns = rm.stamp_ns(header.stamp) if header is not None else 0
        t = (ns or raw.log_time_ns) / rm.NS_PER_S
        if typ == rm.POINTCLOUD2 and sensor is not None and sensor not in (WHEEL, GROUND_TRUTH, ODOMETRY):
            try:
                pts, bad = decode_pointcloud2(msg)
            except PointCloudError as exc:
                self.drop(f"{topic}: {exc}")
                return None
            if bad:
                self.drop("non-finite points", bad)
            return RadarFrame(t=t, sensor=sensor, points=pts)
        if typ == rm.JOINT_STATE and sensor == WHEEL:
            try:
                return rm.wheel_speeds(msg, t)
            except ValueError as exc:
                self.drop(f"{topic}: {exc}")
                return None
        if typ == rm.ODOMETRY and sensor in (GROUND_TRUTH, ODOMETRY):
            x, y, yaw = rm.pose_of(msg)
            return (GroundTruthPose if sensor == GROUND_TRUTH else OdometryPose)(t=t, x=x, y=y, yaw=yaw)
        if typ == rm.LASER_SCAN and (sensor is not None or topic == SCAN_TOPIC):
            return LaserScan(t=t, sensor=sensor or header.frame_id or "laser", angle_min=float(msg.angle_min),
                             angle_increment=float(msg.angle_increment),
                             ranges=np.asarray(msg.ranges, dtype=np.float64))
        if typ == rm.TF_MESSAGE and topic == TF_STATIC_TOPIC:
            for tf in msg.transforms:
                self.log.extrinsics[tf.child_frame_id] = rm.transform_matrix(tf.transform)
                self.log.tf_parent[tf.child_frame_id] = tf.header.frame_id
            return None
        self.log.skipped[topic] = self.log.skipped.get(topic, 0) + 1
        return None


def _event_kind(topic: str, msgtype: str, sensor: str | None) -> type | None:
    """The event type a message on ``topic`` becomes (as :meth:`_Decoder.event` decides), or None."""
    if msgtype == rm.POINTCLOUD2 and sensor is not None and sensor not in (WHEEL, GROUND_TRUTH, ODOMETRY):
        return RadarFrame
    if msgtype == rm.JOINT_STATE and sensor == WHEEL:
        return WheelSpeeds
    if msgtype == rm.ODOMETRY and sensor in (GROUND_TRUTH, ODOMETRY):
        return GroundTruthPose if sensor == GROUND_TRUTH else OdometryPose
    if msgtype == rm.LASER_SCAN and (sensor is not None or topic == SCAN_TOPIC):
        return LaserScan
    return None


@dataclass
class _BagSource:
    """Re-readable event stream of a bag: rosbags' reader when the index is intact (time order),
    else the record walker (file order); decoded message by message through :func:`reorder`."""

    path: Path                 # what rosbags opens
    files: list[Path]          # what the walker walks
    walker: Walker | None
    indexed: bool
    mapping: dict[str, str]
    kinds: dict[str, type | None]      # topic -> event type it decodes to (topics known at open)
    skipped: dict[str, int]            # topics of types that are never decoded (known at open)
    counted: bool                      # counts known at open (index or MCAP summary)
    reorder_s: float
    n_side: int

    def __call__(self, log: Log, kinds: tuple[type, ...] | None) -> Iterator[Event]:
        full = kinds is None
        if full:
            log.dropped, log.skipped = {}, dict(self.skipped)
            if not self.counted:
                log.counts = {}
        decoder = _Decoder(log if full else Log(path=log.path, format=log.format), self.mapping)

        def wanted(topic: str, msgtype: str) -> bool:
            if topic in SIDE_TOPICS or msgtype not in DECODED_TYPES:
                return False
            if full:
                return True
            kind = _event_kind(topic, msgtype, self.mapping.get(topic))
            return kind is not None and issubclass(kind, kinds)

        raws = self._indexed(log, wanted) if self.indexed else self._walked(log, wanted, full)
        late = f"arrived over {self.reorder_s:g} s late for the time-order buffer"
        yield from reorder(self._decode(log, raws, decoder), self.reorder_s, lambda e: decoder.drop(late))

    def _indexed(self, log: Log, wanted: Callable[[str, str], bool]) -> Iterator[RawMessage]:
        from rosbags.highlevel import AnyReader

        n, first, last, at_last = 0, None, -1, 0
        try:
            with AnyReader([self.path]) as reader:
                conns = [c for c in reader.connections if wanted(c.topic, c.msgtype)]
                for conn, t_ns, data in reader.messages(connections=conns):
                    n, at_last, last = n + 1, at_last + 1 if t_ns == last else 1, int(t_ns)
                    first = last if first is None else first
                    yield RawMessage(conn.topic, conn.msgtype, int(t_ns), data, ros1=not reader.is2)
            return
        except Exception as exc:  # noqa: BLE001 - rosbags raises many types on damaged files
            reason = f"{type(exc).__name__}: {exc}"
        if self.walker is None:
            reached = (last - first) / rm.NS_PER_S if first is not None else 0.0
            log.damage = LogTruncated(log.path, n, log.total, reached, f"rosbags stopped reading ({reason})")
            return
        log.warnings.append(f"indexed read failed after {n} messages ({reason}); scanning records for the rest")
        for msg in self._walked(log, wanted, False):   # the rest: what the index read had not reached
            if msg.log_time_ns < last or (msg.log_time_ns == last and at_last > 0):
                at_last -= msg.log_time_ns == last
                continue
            yield msg

    def _walked(self, log: Log, wanted: Callable[[str, str], bool], count: bool) -> Iterator[RawMessage]:
        """The walker's messages; the damage (cut/corrupt record) it meets is reported in ``log``."""
        n, lo, hi = 0, None, None
        count = count and not self.counted
        for file in self.files:
            try:
                for msg in self.walker(file):  # type: ignore[misc]
                    n += 1
                    t = msg.log_time_ns
                    lo, hi = (t, t) if lo is None else (min(lo, t), max(hi, t))
                    if count:
                        log.counts[msg.topic] = log.counts.get(msg.topic, 0) + 1
                        if msg.msgtype not in DECODED_TYPES:
                            log.skipped[msg.topic] = log.skipped.get(msg.topic, 0) + 1
                    if wanted(msg.topic, msg.msgtype):
                        yield msg
            except StreamEnd as exc:
                warning = f"{file.name}: {exc}; all complete records were read by scanning"
                if warning not in log.warnings:
                    log.warnings.append(warning)
            except StreamDamage as exc:
                reached = (hi - lo) / rm.NS_PER_S if lo is not None else 0.0
                log.damage = LogTruncated(log.path, n, None, reached, f"{file.name}: {exc}")
                return

    def _decode(self, log: Log, raws: Iterator[RawMessage], decoder: _Decoder) -> Iterator[Event]:
        i, lo, hi = self.n_side, None, None
        for msg in raws:
            try:
                decoded = decoder.deserialize(msg)
            except Exception as exc:  # noqa: BLE001 - any deserializer failure means corrupt bytes
                reason = f"message on {msg.topic} ({msg.msgtype}) does not deserialize: {type(exc).__name__}: {exc}"
                total = sum(n for t, n in log.counts.items() if t not in self.skipped) if self.counted else None
                log.damage = LogTruncated(log.path, i, total, (hi - lo) / rm.NS_PER_S if lo is not None else 0.0, reason)
                return
            t = msg.log_time_ns
            lo, hi = (t, t) if lo is None else (min(lo, t), max(hi, t))
            i += 1
            event = decoder.event(msg, decoded)
            if event is not None:
                yield event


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

    if path.is_file() and carmen.is_carmen_path(path):
        return carmen.read_carmen(path, robot, recover=recover)
    fmt, rpath, files, walker, indexed = _locate(path)
    head, failed = _Header(), None
    if indexed:
        try:
            _header_indexed(rpath, head)
        except Exception as exc:  # noqa: BLE001 - rosbags raises many types on damaged files
            failed, indexed = f"{type(exc).__name__}: {exc}", False
            head = _Header(total=head.total)
            if walker is not None:
                head.warnings.append(f"indexed read failed ({failed}); scanning records instead")
    counted = indexed
    if not indexed and walker is not None:
        try:
            counted = _header_prefix(files, walker, head)
        except ValueError as exc:
            raise LogError(f"{path}: {exc}") from None
    log = Log(path=path, format=fmt, recover=recover, warnings=list(head.warnings), counts=dict(head.counts))
    if failed is not None and walker is None:
        log.damage = LogTruncated(path, 0, head.total, 0.0, f"rosbags stopped reading ({failed})")
        return log
    side = _Decoder(log, {})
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
    kinds = {t: _event_kind(t, typ, mapping.get(t)) for t, typ in head.types.items()}
    skipped = {t: n for t, n in head.counts.items() if n and head.types.get(t) not in DECODED_TYPES}
    log.skipped = dict(skipped)
    log.total = sum(head.counts[t] for t, k in kinds.items() if k is not None) if counted else None
    log.span_s = (head.span_ns[0] / rm.NS_PER_S, head.span_ns[1] / rm.NS_PER_S) if head.span_ns else None
    log.source = _BagSource(rpath, files, walker, indexed, mapping, kinds, skipped, counted, reorder_s, len(head.side))
    return log
