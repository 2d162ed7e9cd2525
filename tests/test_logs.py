"""Reading logs: the real ti_mmwave_rospkg ROS 1 bag, ROS 2 db3/MCAP bags, damaged files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Rosbag1Reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from mmwave_slam.io.bags import BagRecorder, write_bag
from mmwave_slam.io.events import LaserScan, RadarFrame, WheelSpeeds
from mmwave_slam.io.logs import LogError, LogTruncated, open_log, parse_topic_map
from mmwave_slam.io.pointcloud2 import PointCloudError, decode_pointcloud2
from mmwave_slam.io.ros_messages import Builder

REAL_BAG = "rosbag/ti_mmwave_rospkg_demo.bag"
TOPIC = "/ti_mmwave/radar_scan_pcl"
TS2 = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def real_log(shared_data):
    return open_log(shared_data / REAL_BAG, robot="turtlebot3_1radar")


def test_real_bag_loads(real_log, shared_data):
    frames = list(real_log.events())
    assert real_log.format == "rosbag1" and real_log.damage is None and real_log.warnings == []
    assert len(frames) == 412 and all(isinstance(f, RadarFrame) and f.sensor == "front" for f in frames)
    assert np.median([len(f.points) for f in frames]) == pytest.approx(41, abs=3)
    assert real_log.duration_s == pytest.approx(40.1, abs=0.5)
    assert np.all(np.diff([f.t for f in frames]) >= 0)
    assert real_log.counts[TOPIC] == 412
    # the other topics are counted, not silently lost
    assert real_log.skipped == {"/sensor_platform/imu": 8270, "/sensor_platform/baro": 2057,
                                "/sensor_platform/radar_right/trigger": 413}
    # direct decode of the first raw message, field by field with struct (stamp is 0: bag time is used)
    with Rosbag1Reader(shared_data / REAL_BAG) as reader:
        conn = next(c for c in reader.connections if c.topic == TOPIC)
        _, t_ns, raw = next(reader.messages(connections=[conn]))
    msg = get_typestore(Stores.ROS1_NOETIC).deserialize_ros1(raw, "sensor_msgs/msg/PointCloud2")
    assert msg.header.stamp.sec == 0 and frames[0].t == t_ns / 1e9
    data = bytes(msg.data)
    want = [[*struct.unpack_from("<fff", data, i * 32), struct.unpack_from("<f", data, i * 32 + 20)[0],
             struct.unpack_from("<f", data, i * 32 + 16)[0]] for i in range(msg.width)]
    np.testing.assert_array_equal(frames[0].points, np.array(want))


def test_topic_map_instead_of_robot(shared_data, real_log):
    log = open_log(shared_data / REAL_BAG, topic_map={TOPIC: "front"})
    assert [f.t for f in log.events()] == [f.t for f in real_log.events()]
    unmapped = open_log(shared_data / REAL_BAG)
    assert unmapped.event_list == [] and unmapped.skipped[TOPIC] == 412
    assert parse_topic_map([f"{TOPIC}=front", "/odom = odometry"]) == {TOPIC: "front", "/odom": "odometry"}
    with pytest.raises(LogError, match="TOPIC=SENSOR"):
        parse_topic_map(["/ti_mmwave/radar_scan_pcl"])
    typo = open_log(shared_data / REAL_BAG, topic_map={"/ti_mmwave/radar_scan": "front"})
    assert any("not in the log" in w for w in typo.warnings)


def _cloud(fields, data, width, point_step, row_step=None, height=1, bigendian=False):
    pf = TS2.types["sensor_msgs/msg/PointField"]
    hdr = Builder(TS2).header(0, "r")
    return TS2.types["sensor_msgs/msg/PointCloud2"](
        header=hdr, height=height, width=width, fields=[pf(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=bigendian, point_step=point_step, row_step=row_step or width * point_step,
        data=np.frombuffer(data, dtype=np.uint8), is_dense=False)


def test_pointcloud_decoding_uses_the_message_layout():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(6, 5))
    # big endian float64 fields in another order, 2 rows padded to 64 bytes each
    dt = np.dtype({"names": ["snr", "x", "y", "z", "doppler"], "formats": [">f8"] * 5,
                   "offsets": [0, 8, 16, 24, 32], "itemsize": 40})
    arr = np.zeros(6, dtype=dt)
    for name, col in (("x", 0), ("y", 1), ("z", 2), ("doppler", 3), ("snr", 4)):
        arr[name] = pts[:, col]
    rows = np.zeros((2, 128), dtype=np.uint8)
    rows[:, :120] = np.frombuffer(arr.tobytes(), dtype=np.uint8).reshape(2, 120)
    msg = _cloud([("snr", 0, 8), ("x", 8, 8), ("y", 16, 8), ("z", 24, 8), ("doppler", 32, 8)], rows.tobytes(),
                 width=3, height=2, point_step=40, row_step=128, bigendian=True)
    got, dropped = decode_pointcloud2(msg)
    np.testing.assert_array_equal(got, pts)
    assert dropped == 0
    # xyz only: Doppler and SNR are unknown (NaN); NaN points are dropped and counted
    xyz = pts[:, :3].astype("<f4").copy()
    xyz[2, 1] = np.nan
    got, dropped = decode_pointcloud2(_cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], xyz.tobytes(), 6, 12))
    assert dropped == 1 and got.shape == (5, 5) and np.isnan(got[:, 3:]).all()
    np.testing.assert_array_equal(got[:, :3], np.delete(xyz, 2, axis=0))
    with pytest.raises(PointCloudError, match="no field"):
        decode_pointcloud2(_cloud([("x", 0, 7), ("y", 4, 7)], xyz.tobytes(), 6, 12))
    with pytest.raises(PointCloudError, match="inconsistent"):
        decode_pointcloud2(_cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], xyz.tobytes()[:50], 6, 12))


def test_ros2_db3_bag_from_the_driver(tmp_path):
    """A ROS 2 sqlite3 bag as ti_mmwave_rospkg (ROS 2) writes it, with a zero header stamp."""
    pts = np.random.default_rng(6).normal(size=(9, 5))
    frame = RadarFrame(0.0, "front", pts)
    path = tmp_path / "ros2_db3"
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection(TOPIC, "sensor_msgs/msg/PointCloud2", typestore=TS2)
        other = writer.add_connection("/status", "std_msgs/msg/String", typestore=TS2)
        for i in range(5):
            msg = Builder(TS2).pointcloud(frame, 0)
            writer.write(conn, 1_700_000_000_000_000_000 + i * 100_000_000, TS2.serialize_cdr(msg, msg.__msgtype__))
        status = TS2.types["std_msgs/msg/String"](data="ok")
        writer.write(other, 1_700_000_000_000_000_000, TS2.serialize_cdr(status, "std_msgs/msg/String"))
    for p in (path, next(path.glob("*.db3"))):
        log = open_log(p, topic_map={TOPIC: "front"})
        frames = list(log.events())
        assert log.format == "rosbag2" and len(frames) == 5 and log.skipped == {"/status": 1}
        assert frames[1].t == pytest.approx(1_700_000_000.1, abs=1e-6)
        np.testing.assert_array_equal(frames[0].points, pts.astype(np.float32))


def test_not_a_log(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        open_log(tmp_path / "missing.bag")
    (tmp_path / "notes.bag").write_text("hello")
    with pytest.raises(LogError, match="not a supported log"):
        open_log(tmp_path / "notes.bag")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match="not a rosbag2 directory"):
        open_log(tmp_path / "empty")


# --- damage ----------------------------------------------------------------------------------

def _events_until_error(log):
    got = []
    with pytest.raises(LogTruncated) as err:
        for e in log.events():
            got.append(e)
    return got, err.value


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.55, 0.81, 0.999])
def test_cut_ros1_bag_keeps_what_precedes_the_cut(shared_data, tmp_path, real_log, fraction):
    data = (shared_data / REAL_BAG).read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * fraction)])
    log = open_log(cut, robot="turtlebot3_1radar")
    got, err = _events_until_error(log)
    assert "read " in str(err) and " of ? messages, up to t=" in str(err) and "then:" in str(err)
    full = real_log.event_list
    # what is read is exactly a prefix of the real bag; ~ the fraction of it (the bag is ~uniform)
    assert [e.t for e in got] == [e.t for e in full[: len(got)]]
    assert abs(len(got) / len(full) - fraction) < 0.05
    assert err.t_reached == pytest.approx(fraction * 40.26, abs=2.5)
    recovered = open_log(cut, robot="turtlebot3_1radar", recover=True)
    assert len(list(recovered.events())) == len(got) and recovered.damage is not None


def test_corrupt_ros1_message_in_the_middle(shared_data, tmp_path, real_log):
    """ROS 1 bags carry no checksum: damage is found when it breaks the structure of a message."""
    data = bytearray((shared_data / REAL_BAG).read_bytes())
    with Rosbag1Reader(shared_data / REAL_BAG) as reader:
        conn = next(c for c in reader.connections if c.topic == TOPIC)
        raws = [raw for _, _, raw in reader.messages(connections=[conn])]
    pos = data.index(raws[206])  # the serialized PointCloud2 of frame 206 of 412
    data[pos + 24: pos + 28] = struct.pack("<I", 0x7FFFFFFF)  # its number of PointFields
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    got, err = _events_until_error(open_log(bad, robot="turtlebot3_1radar"))
    assert "does not deserialize" in err.reason and TOPIC in err.reason
    assert [e.t for e in got] == [e.t for e in real_log.event_list[: len(got)]]
    assert len(got) == 206


def _mcap_run(path: Path, seconds: int) -> list:
    """A recording of 50 Hz wheel speeds with one flushed chunk per second."""
    events = []
    with BagRecorder(path, "thesis_3radar", flush_period_s=None) as rec:
        for i in range(seconds * 50):
            events.append(WheelSpeeds(i * 0.02, float(i), 0.5))
            rec.write(events[-1])
            if i % 50 == 49:
                rec.flush()
    return events


def _mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an MCAP file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = data[pos], int.from_bytes(data[pos + 1: pos + 9], "little")
        out.append((pos, op, length))
        pos += 9 + length
    return out


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.77, 1.0])
def test_cut_mcap_keeps_what_precedes_the_cut(tmp_path, fraction):
    events = _mcap_run(tmp_path / "run", 10)
    data = (tmp_path / "run" / "run.mcap").read_bytes()
    data_end = next(pos for pos, op, _ in _mcap_records(data) if op == 0x0F)  # DataEnd: the summary follows
    end = int(data_end * fraction) if fraction < 1 else data_end + 40  # 1.0: cut inside the summary
    for target in (tmp_path / "cutdir", tmp_path / "cut.mcap"):  # as a rosbag2 directory and as a bare file
        if target.suffix:
            target.write_bytes(data[:end])
        else:
            target.mkdir()
            (target / "metadata.yaml").write_text((tmp_path / "run" / "metadata.yaml").read_text().replace("run.mcap", "cutdir.mcap"))
            (target / "cutdir.mcap").write_bytes(data[:end])
        log = open_log(target)
        if fraction == 1.0:  # every message is before the cut: nothing is lost, the damage is only noted
            assert [e.left for e in log.events()] == [e.left for e in events]
            assert log.damage is None and (log.warnings or target.suffix)
            continue
        got, err = _events_until_error(log)
        assert [e.left for e in got] == [e.left for e in events[: len(got)]]
        # whole one-second chunks are lost at most (uncompressed cut chunks even keep their records)
        assert len(got) >= int(fraction * len(events)) - 50 - 5
        assert "cut" in err.reason


def test_flipped_bytes_in_mcap_chunk_are_detected(tmp_path):
    events = _mcap_run(tmp_path / "run", 10)
    data = bytearray((tmp_path / "run" / "run.mcap").read_bytes())
    chunks = [pos for pos, op, _ in _mcap_records(bytes(data)) if op == 0x06]
    pos = chunks[len(chunks) // 2] + 9 + 40 + 300  # inside the records of the middle chunk (of 10)
    data[pos: pos + 3] = bytes(b ^ 0x5A for b in data[pos: pos + 3])
    (tmp_path / "run" / "run.mcap").write_bytes(bytes(data))
    got, err = _events_until_error(open_log(tmp_path / "run"))
    assert "CRC" in err.reason
    assert [e.left for e in got] == [e.left for e in events[: len(got)]]
    assert len(got) == 50 * (len(chunks) // 2)


@pytest.mark.parametrize("seed", range(4))
def test_random_damage_never_gives_a_stack_trace(shared_data, tmp_path, seed):
    rng = np.random.default_rng(seed)
    sources = [(shared_data / REAL_BAG).read_bytes()]
    write_bag(tmp_path / "ours", [WheelSpeeds(i * 0.02, 1.0, 2.0) for i in range(500)], "thesis_3radar")
    sources.append((tmp_path / "ours" / "ours.mcap").read_bytes())
    for k, src in enumerate(sources):
        data = bytearray(src)
        for pos in rng.integers(20, len(data), 3):
            data[pos: pos + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        path = tmp_path / f"damaged{k}{'.bag' if k == 0 else '.mcap'}"
        path.write_bytes(bytes(data[: int(rng.integers(len(data) // 2, len(data)))]))
        try:
            log = open_log(path, robot="turtlebot3_1radar")
            for _ in log.events():
                pass
        except LogError as exc:
            assert str(exc)


# --- streaming -------------------------------------------------------------------------------

def test_reorder_is_the_stable_sort_and_counts_what_is_too_late():
    from mmwave_slam.io.events import reorder

    rng = np.random.default_rng(7)
    t = np.round(np.arange(400) * 0.01 + rng.uniform(0, 0.3, 400), 2)   # jitter < the 0.5 s window, ties
    events = [WheelSpeeds(float(x), float(i), 0.0) for i, x in enumerate(t)]
    late: list = []
    got = list(reorder(events, 0.5, late.append))
    want = sorted(events, key=lambda e: e.t)   # stable: ties keep arrival order
    assert [e.left for e in got] == [e.left for e in want] and late == []
    events.insert(300, WheelSpeeds(0.5, -1.0, 0.0))                      # ~2.5 s late
    got = list(reorder(events, 0.5, late.append))
    assert [e.left for e in late] == [-1.0] and len(got) == 400
    assert np.all(np.diff([e.t for e in got]) >= 0)


def test_bag_events_stream_without_holding_the_log(tmp_path):
    """A bag is decoded while consumed: the memory in flight is a small part of the log's events,
    and each events() call reads the file again (same events, a filtered pass decodes less)."""
    import tracemalloc

    rng = np.random.default_rng(3)
    events = []
    for i in range(400):   # 20 s: 20 Hz radar frames of 2000 points (40 kB each as float32) + wheels
        events.append(RadarFrame(i * 0.05, "front", rng.normal(size=(2000, 5))))
        events.append(WheelSpeeds(i * 0.05 + 0.01, 1.0, 1.0))
    path = write_bag(tmp_path / "big.mcap", events, "thesis_3radar")
    all_bytes = sum(e.points.astype(np.float32).nbytes for e in events if isinstance(e, RadarFrame))
    log = open_log(path)
    assert log.total == len(events) and log.in_memory is None and log.span_s[1] == pytest.approx(19.96)
    tracemalloc.start()
    n = 0
    for e in log.events():
        n += 1
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert n == len(events) and log.in_memory is None
    assert peak < 0.35 * all_bytes, (peak, all_bytes)    # measured 0.25: ~1 s of frames (reorder buffer) + a chunk
    wheels = list(log.events((WheelSpeeds,)))
    np.testing.assert_allclose([e.t for e in wheels], [e.t for e in events if isinstance(e, WheelSpeeds)], atol=1e-9)
    assert log.has_events(RadarFrame) and not log.has_events(LaserScan)


def test_cut_bare_mcap_streams_then_reports_the_damage(tmp_path):
    events = [WheelSpeeds(i * 0.02, float(i), 0.5) for i in range(2000)]
    data = write_bag(tmp_path / "w.mcap", events, "thesis_3radar").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = open_log(cut)
    assert log.damage is None and log.total is None   # no summary: found while streaming
    got, err = _events_until_error(log)
    assert " of ? messages, up to t=" in str(err) and "cut" in err.reason and log.damage is err
    assert [e.left for e in got] == [e.left for e in events[: len(got)]] and len(got) > 500
