"""The ROS 2 MCAP recorder: layout of the real ti_mmwave_rospkg driver, round trip, durability."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Rosbag1Reader
from rosbags.typesys import Stores, get_typestore

from mmwave_slam.configs.robot import load_robot
from mmwave_slam.io.bags import META_TOPIC, BagRecorder, BagWriteError, write_bag
from mmwave_slam.io.events import GroundTruthPose, LaserScan, OdometryPose, RadarFrame, WheelSpeeds
from mmwave_slam.io.logs import open_log

REAL_BAG = "rosbag/ti_mmwave_rospkg_demo.bag"
REAL_TOPIC = "/ti_mmwave/radar_scan_pcl"


def synthetic_events(duration: float, rng: np.random.Generator) -> list:
    """A small time-ordered run: 3 radars at 13.3 Hz, wheels and ground truth at 50 Hz, one scan."""
    events: list = []
    for i in range(int(duration * 50)):
        t = i * 0.02
        events.append(WheelSpeeds(t, 1.0 + 0.3 * np.sin(t), 1.1 - 0.2 * np.cos(t)))
        events.append(GroundTruthPose(t, 0.1 * t, -0.05 * t, np.pi * np.sin(0.3 * t)))
    for k, name in enumerate(("front", "left", "right")):
        for i in range(int(duration / 0.075)):
            events.append(RadarFrame(i * 0.075 + 0.001 * k + 0.0003, name, rng.normal(size=(int(rng.integers(0, 40)), 5))))
    ranges = rng.uniform(0.1, 10.0, 360)
    ranges[::7] = np.inf
    events.append(LaserScan(duration / 2 + 1e-4, "laser", -np.pi, 2 * np.pi / 360, ranges))
    events.append(OdometryPose(duration / 2 + 2e-4, 1.5, -2.5, -3.0))
    events.sort(key=lambda e: e.t)
    return events


def assert_same_events(got: list, want: list) -> None:
    assert len(got) == len(want)
    assert [type(e) for e in got] == [type(e) for e in want]
    for g, w in zip(got, want):
        assert abs(g.t - w.t) < 1e-9
        if isinstance(w, RadarFrame):
            assert g.sensor == w.sensor
            np.testing.assert_allclose(g.points, w.points.astype(np.float32), rtol=0, atol=0)
        elif isinstance(w, WheelSpeeds):
            assert (g.left, g.right) == (w.left, w.right)
        elif isinstance(w, (GroundTruthPose, OdometryPose)):
            np.testing.assert_allclose([g.x, g.y], [w.x, w.y], atol=1e-12)
            assert abs(np.angle(np.exp(1j * (g.yaw - w.yaw)))) < 1e-9
        elif isinstance(w, LaserScan):
            assert g.sensor == w.sensor
            np.testing.assert_allclose([g.angle_min, g.angle_increment], [w.angle_min, w.angle_increment], rtol=1e-6)
            np.testing.assert_array_equal(g.ranges, w.ranges.astype(np.float32))


@pytest.fixture(scope="module")
def robot():
    return load_robot("thesis_3radar")


def test_round_trip_event_for_event(tmp_path, robot):
    events = synthetic_events(4.0, np.random.default_rng(7))
    path = write_bag(tmp_path / "run", events, "thesis_3radar", {"world": "corridor", "seed": 42})
    log = open_log(path)
    assert log.warnings == [] and log.damage is None and log.dropped == {}
    assert_same_events(list(log.events()), events)
    assert log.robot_name == "thesis_3radar" and log.robot == robot  # the robot comes back from the meta topic
    assert log.metadata["world"] == "corridor" and log.metadata["seed"] == 42
    assert log.metadata["software"].startswith("mmwave-slam ")
    for radar in robot.radars:
        assert log.tf_parent[f"radar_{radar.name}"] == "base_link"
        np.testing.assert_allclose(log.extrinsics[f"radar_{radar.name}"], robot.extrinsic(radar.name), atol=1e-9)
    assert log.counts[robot.radars[0].topic] == sum(isinstance(e, RadarFrame) and e.sensor == "front" for e in events)


def test_point_layout_matches_real_ti_mmwave_bag(shared_data, tmp_path):
    with Rosbag1Reader(shared_data / REAL_BAG) as reader:
        conn = next(c for c in reader.connections if c.topic == REAL_TOPIC)
        _, _, raw = next(reader.messages(connections=[conn]))
    real = get_typestore(Stores.ROS1_NOETIC).deserialize_ros1(raw, "sensor_msgs/msg/PointCloud2")
    points = np.random.default_rng(1).normal(size=(12, 5))
    write_bag(tmp_path / "b", [RadarFrame(1.0, "front", points)], "turtlebot3_1radar")
    with AnyReader([tmp_path / "b"]) as reader:
        conn = next(c for c in reader.connections if c.topic == REAL_TOPIC)
        _, _, data = next(reader.messages(connections=[conn]))
        ours = reader.deserialize(data, conn.msgtype)
    key = lambda m: [(f.name, f.offset, f.datatype, f.count) for f in m.fields]  # noqa: E731
    assert key(ours) == key(real)
    for attr in ("height", "point_step", "is_bigendian", "is_dense"):
        assert getattr(ours, attr) == getattr(real, attr), attr
    assert ours.header.frame_id == "radar_front" and ours.width == 12 and ours.row_step == 12 * 32
    raw_pts = np.frombuffer(ours.data, dtype="<f4").reshape(12, 8)
    np.testing.assert_array_equal(raw_pts[:, [0, 1, 2, 4, 5]], points[:, [0, 1, 2, 4, 3]].astype(np.float32))


def test_bag_is_a_standard_rosbag2(tmp_path):
    events = synthetic_events(1.0, np.random.default_rng(2))
    path = write_bag(tmp_path / "std", events, "thesis_3radar", {"seed": 1})
    meta = (path / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "mmwave_slam.robot: thesis_3radar" in meta
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert reader.message_count == len(events) + 2
        meta_conn = next(c for c in reader.connections if c.topic == META_TOPIC)
        _, _, raw = next(reader.messages(connections=[meta_conn]))
        assert json.loads(reader.deserialize(raw, meta_conn.msgtype).data)["seed"] == 1
    assert types["/wheel_speeds"] == "sensor_msgs/msg/JointState"
    assert types["/ground_truth"] == types["/odom"] == "nav_msgs/msg/Odometry"
    assert types["/tf_static"] == "tf2_msgs/msg/TFMessage" and types["/scan"] == "sensor_msgs/msg/LaserScan"
    data = (path / "std.mcap").read_bytes()
    start = data.index(b"\x06", 8)  # first chunk record (after the 8-byte magic and the header record)
    body = 1 + 8
    size = int.from_bytes(data[start + body + 16: start + body + 24], "little")
    crc = int.from_bytes(data[start + body + 24: start + body + 28], "little")
    comp_len = int.from_bytes(data[start + body + 28: start + body + 32], "little")
    rec_start = start + body + 32 + comp_len + 8
    assert crc != 0 and crc == zlib.crc32(data[rec_start: rec_start + size])


def test_recorder_rejects_bad_use(tmp_path):
    write_bag(tmp_path / "x", [], "thesis_3radar")
    with pytest.raises(BagWriteError, match="exists already"):
        write_bag(tmp_path / "x", [], "thesis_3radar")
    with pytest.raises(BagWriteError, match="no radar 'back'"):
        write_bag(tmp_path / "y", [RadarFrame(0.0, "back", np.zeros((1, 5)))], "thesis_3radar")
    with pytest.raises(BagWriteError, match="not JSON"):
        write_bag(tmp_path / "z", [], "thesis_3radar", {"f": object()} | {"g": {1, 2}})
    with pytest.raises(ValueError, match="negative"):
        write_bag(tmp_path / "w", [WheelSpeeds(-1.0, 0, 0)], "thesis_3radar")
    assert open_log(tmp_path / "x").event_list == []


RECORDER_SCRIPT = """
import sys, time
from mmwave_slam.io.bags import BagRecorder
from mmwave_slam.io.events import WheelSpeeds
with BagRecorder(sys.argv[1], "thesis_3radar", {"seed": 3}) as rec:
    i = 0
    while True:
        rec.write(WheelSpeeds(i * 0.02, float(i), -float(i)))
        print(i, flush=True)
        i += 1
        time.sleep(0.02)
"""


def _record_then(sig: int, path: Path, n_wait: int) -> int:
    proc = subprocess.Popen([sys.executable, "-c", RECORDER_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    last = -1
    try:
        for line in proc.stdout:
            last = int(line)
            if last >= n_wait:
                break
        proc.send_signal(sig)
        proc.wait(timeout=60)   # finalizing is quick; slack for a loaded machine
    finally:
        if proc.poll() is None:
            proc.kill()
    return last


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "killed"
    last = _record_then(signal.SIGKILL, path, n_wait=120)  # ~2.4 s of recording at 50 Hz
    assert not (path / "metadata.yaml").exists()  # really killed, never finalized
    log = open_log(path, recover=True)
    got = [e for e in log.events() if isinstance(e, WheelSpeeds)]
    # every message written more than the flush period (1 s) + 0.5 s scheduling slack before the kill is there
    assert len(got) >= last + 1 - int(1.5 / 0.02)
    assert [e.left for e in got] == [float(i) for i in range(len(got))]
    assert log.metadata["seed"] == 3 and log.robot_name == "thesis_3radar"


def test_ctrl_c_finalizes_the_bag(tmp_path):
    path = tmp_path / "interrupted"
    last = _record_then(signal.SIGINT, path, n_wait=10)
    assert (path / "metadata.yaml").exists()
    log = open_log(path)
    assert log.warnings == [] and log.damage is None
    assert len(log.event_list) >= last + 1


def test_write_and_read_speed_short_run(tmp_path):
    events = synthetic_events(20.0, np.random.default_rng(3))
    open_log(write_bag(tmp_path / "warm", events[:50], "thesis_3radar"))  # builds the (de)serializers
    t0 = time.process_time()
    path = write_bag(tmp_path / "speed", events, "thesis_3radar")
    t1 = time.process_time()
    n = sum(1 for _ in open_log(path).events())
    t2 = time.process_time()
    assert n == len(events)
    # CPU time of this process (robust to the shared machine's load); a 120 s run is 6x this and
    # must stay under ~3 s each (docs/recordings.md has the measured numbers)
    assert t1 - t0 < 1.5 and t2 - t1 < 1.5, (t1 - t0, t2 - t1)


@pytest.mark.slow
def test_write_and_read_speed_120s_three_radars(tmp_path):
    events = synthetic_events(120.0, np.random.default_rng(4))
    t0 = time.process_time()
    path = write_bag(tmp_path / "speed", events, "thesis_3radar")
    t1 = time.process_time()
    n = sum(1 for _ in open_log(path).events())
    t2 = time.process_time()
    print(f"\n120 s, 3 radars, {len(events)} messages: write {t1 - t0:.2f} s, read {t2 - t1:.2f} s (CPU)")
    assert n == len(events) and t1 - t0 < 3.0 and t2 - t1 < 3.0, (t1 - t0, t2 - t1)


def test_recorder_flush_makes_chunks_readable_while_open(tmp_path):
    path = tmp_path / "open"
    with BagRecorder(path, "thesis_3radar", flush_period_s=None) as rec:
        for i in range(10):
            rec.write(WheelSpeeds(i * 0.1, 1.0, 2.0))
        rec.flush()
        log = open_log(path)  # while still open: no footer, no metadata.yaml
        assert len(log.event_list) == 10 and log.damage is None
        assert any("without an MCAP footer" in w for w in log.warnings)


def test_simulated_run_round_trips(tmp_path, robot):
    pytest.importorskip("mmwave_slam.sim.simulator")
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    run = simulate(load_world("thesis_corridor"), robot, 10.0, seed=11, lidar=True)
    kinds = {type(e) for e in run.events}
    assert {RadarFrame, WheelSpeeds, GroundTruthPose, LaserScan} <= kinds
    path = write_bag(tmp_path / "sim", run.events, robot, {"world": run.world_name, "seed": run.seed})
    log = open_log(path)
    assert log.damage is None and log.warnings == [] and log.dropped == {}
    assert log.metadata["world"] == "thesis_corridor" and log.metadata["seed"] == 11
    assert_same_events(list(log.events()), run.events)
