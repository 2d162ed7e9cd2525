"""The bag side of :func:`mmwave_slam.io.logs.open_log`: header facts read at open (rosbags' index
or the MCAP summary, the metadata and tf_static messages) and the re-readable, streaming event
source of a bag (rosbags' reader in time order, else the record walker of :mod:`io.bag_stream` in
file order), decoded message by message and put in time order by :func:`io.events.reorder`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from mmwave_slam.io import ros_messages as rm
from mmwave_slam.io.bag_stream import (MCAP_MAGIC, ROS1_MAGIC, RawMessage, StreamDamage, StreamEnd, mcap_summary,
                                       stream_mcap, stream_rosbag1)
from mmwave_slam.io.bags import META_TOPIC, SCAN_TOPIC, TF_STATIC_TOPIC, TYPESTORE
from mmwave_slam.io.events import Event, GroundTruthPose, LaserScan, OdometryPose, RadarFrame, WheelSpeeds, reorder
from mmwave_slam.io.logs import DECODED_TYPES, GROUND_TRUTH, ODOMETRY, WHEEL, Log, LogError, LogTruncated
from mmwave_slam.io.pointcloud2 import PointCloudError, decode_pointcloud2

# --- the header: what a log says before its events are decoded -------------------------------

SIDE_TOPICS = (META_TOPIC, TF_STATIC_TOPIC)   # read at open: the run needs them before the first event


@dataclass
class Header:
    types: dict[str, str] = field(default_factory=dict)   # topic -> message type (ROS 2 style)
    counts: Counter = field(default_factory=Counter)
    total: int | None = None                               # all messages, from the index
    span_ns: tuple[int, int] | None = None
    side: list[RawMessage] = field(default_factory=list)   # metadata and tf_static messages
    warnings: list[str] = field(default_factory=list)


def header_indexed(path: Path, head: Header) -> None:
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


def header_prefix(files: list[Path], walker: Walker, head: Header) -> bool:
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


def locate(path: Path) -> tuple[str, Path, list[Path], Walker | None, bool]:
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


class Decoder:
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


def event_kind(topic: str, msgtype: str, sensor: str | None) -> type | None:
    """The event type a message on ``topic`` becomes (as :meth:`Decoder.event` decides), or None."""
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
class BagSource:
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
        decoder = Decoder(log if full else Log(path=log.path, format=log.format), self.mapping)

        def wanted(topic: str, msgtype: str) -> bool:
            if topic in SIDE_TOPICS or msgtype not in DECODED_TYPES:
                return False
            if full:
                return True
            kind = event_kind(topic, msgtype, self.mapping.get(topic))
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

    def _decode(self, log: Log, raws: Iterator[RawMessage], decoder: Decoder) -> Iterator[Event]:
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
