"""Hardware in the loop without hardware: the live runner against HilSimulator (ptys + virtual CAN)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mmwave_slam.configs.robot import load_robot
from mmwave_slam.io.can_encoders import rpm_to_rad_s
from mmwave_slam.io.events import RadarFrame, WheelSpeeds
from mmwave_slam.io.live import LiveRunner
from mmwave_slam.io.logs import open_log
from mmwave_slam.io.ti_uart import decode_stream
from mmwave_slam.sim.hil import HilSimulator, encode_radar_frame

ROBOT = load_robot("thesis_3radar")
WORLD = "thesis_corridor"
RPM_QUANTUM = float(rpm_to_rad_s(1.0, ROBOT.drive))  # rad/s of one motor rpm


def _runner(hil: HilSimulator, out, **kw) -> LiveRunner:
    ports = hil.ports
    return LiveRunner(hil.robot, out, cli_ports={n: p[0] for n, p in ports.items()},
                      data_ports={n: p[1] for n, p in ports.items()}, can_interface=hil.can_interface,
                      can_channel=hil.can_channel, **kw)


def _wait(pred, timeout_s: float, runner: LiveRunner | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if runner is not None:
            runner.poll()
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_encoded_frame_decodes_back_to_the_simulated_points():
    hil = HilSimulator(WORLD, ROBOT, 1.0, 3)
    try:
        frame = next(e for e in hil.run.events if isinstance(e, RadarFrame) and len(e.points) > 3)
        frames, stats = decode_stream(encode_radar_frame(frame, cpu_cycles=123))
        assert len(frames) == 1 and not stats.frames_bad and frames[0].frame_number == frame.frame_number
        back = frames[0].to_radar_frame(0.0, frame.sensor).points
        np.testing.assert_array_equal(back[:, :4], frame.points[:, :4].astype(np.float32))
        np.testing.assert_allclose(back[:, 4], frame.points[:, 4], atol=0.05 + 1e-9)  # 0.1 dB steps
    finally:
        hil.stop()


def test_live_records_exactly_what_the_sensors_sent(tmp_path):
    """5 s of the thesis corridor, three radars + encoders, through the real drivers into the bag."""
    with HilSimulator(WORLD, ROBOT, 5.0, 1) as hil:
        status = _runner(hil, tmp_path / "run").run(duration_s=12.0, until=hil.finished.is_set)
        hil_cli = {n: r.cli_lines for n, r in hil.radars.items()}
    assert hil.finished.is_set() and status.late == 0 and status.recorded > 0
    assert all(lines[0] == "sensorStop" and lines[-1] == "sensorStart" for lines in hil_cli.values())
    log = open_log(tmp_path / "run" / "bag")
    assert log.damage is None and log.robot_name == "thesis_3radar"
    events = list(log.events())
    truth = {n: [e for e in hil.run.of_type(RadarFrame) if e.sensor == n] for n in hil.radars}
    for name, sent in hil.sent_frames.items():
        rec = [e for e in events if isinstance(e, RadarFrame) and e.sensor == name]
        # frames before sensorStart were never sent: at most the first 0.5 s of the run
        assert len(truth[name]) - 7 <= len(sent) <= len(truth[name])
        assert len(sent) - 1 <= len(rec) <= len(sent)  # the last frame may be cut at the edge
        assert status.radars[name].dropped == 0 and status.radars[name].bad == 0
        for (wall, want), got in zip(sent, rec):
            assert abs(got.t - wall) < 0.05  # host clock, smoothed by the cycle counter
            np.testing.assert_array_equal(got.points[:, :4], want.points[:, :4].astype(np.float32))
            np.testing.assert_allclose(got.points[:, 4], want.points[:, 4], atol=0.05 + 1e-4)
    wheels = [e for e in events if isinstance(e, WheelSpeeds)]
    assert len(hil.sent_wheels) == len(hil.run.of_type(WheelSpeeds))
    # a virtual bus only delivers to buses already open: ticks before the runner's bus opened are gone
    # the first recorded tick is the sent one nearest its stamp among those with its values (the stamp is
    # the host clock smoothed, up to tens of ms off under load: a cut by time alone miscounts the start)
    def _same(want, got):
        return abs(got.left - want.left) <= RPM_QUANTUM / 2 + 1e-12 and abs(got.right - want.right) <= RPM_QUANTUM / 2 + 1e-12
    first = min((i for i, (_, e) in enumerate(hil.sent_wheels) if _same(e, wheels[0])),
                key=lambda i: abs(hil.sent_wheels[i][0] - wheels[0].t))
    sent = hil.sent_wheels[first:]
    # the runner was up within 1 s (50 ticks); on an idle host it takes < 0.2 s, with both cores busy ~0.4 s
    assert len(sent) >= len(hil.sent_wheels) - 50
    assert len(sent) - 1 <= len(wheels) <= len(sent)
    for (wall, want), got in zip(sent, wheels):
        assert abs(got.t - wall) < 0.05
        assert _same(want, got)
    assert (tmp_path / "run" / "can.log").stat().st_size > 0


def test_silent_radar_and_quiet_bus(tmp_path):
    with HilSimulator(WORLD, ROBOT, 8.0, 2) as hil:
        with _runner(hil, tmp_path / "run") as runner:
            assert _wait(lambda: all(s.status == "running" and s.received > 3 for s in runner.status().radars.values())
                         and not runner.wheels_stale, 3.0, runner)
            hil.pause_radar("left")
            assert _wait(lambda: runner.status().radars["left"].status == "silent", 2.0, runner)
            before = {n: s.received for n, s in runner.status().radars.items()}
            _wait(lambda: False, 0.5, runner)
            st = runner.status()
            assert st.radars["left"].received == before["left"]
            assert st.radars["front"].received >= before["front"] + 4 and st.radars["right"].received >= before["right"] + 4
            assert "left SILENT" in st.line() and "front " in st.line()
            hil.resume_radar("left")
            assert _wait(lambda: runner.status().radars["left"].status == "running"
                         and runner.status().radars["left"].received > before["left"] + 2, 2.0, runner)
            hil.pause_can()
            assert _wait(lambda: runner.wheels_stale, 2.0, runner)
            assert "STALE" in runner.status().line() and runner.status().radars["front"].status == "running"
            hil.resume_can()
            assert _wait(lambda: not runner.wheels_stale, 2.0, runner)
        warnings = "\n".join(runner.warnings)
    assert "radar left: silent" in warnings and "radar left: back" in warnings and "CAN: silent" in warnings


_LIVE_SCRIPT = """
import sys
from mmwave_slam import cli
from mmwave_slam.sim.hil import HilSimulator
hil = HilSimulator("thesis_corridor", "thesis_3radar", 60.0, 4).start()
sys.exit(cli.main(["live", "--robot", "thesis_3radar", "--out", sys.argv[1], *hil.live_args()]))
"""


def _live_subprocess(out):
    return subprocess.Popen([sys.executable, "-c", _LIVE_SCRIPT, str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for_bag(out, proc, seconds_after: float) -> None:
    assert _wait(lambda: (out / "bag").is_dir() or proc.poll() is not None, 30.0)
    assert proc.poll() is None, proc.communicate()
    time.sleep(seconds_after)


def test_sigkill_keeps_a_readable_bag(tmp_path):
    out = tmp_path / "run"
    proc = _live_subprocess(out)
    try:
        _wait_for_bag(out, proc, 4.0)
        killed = time.time()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert not (out / "bag" / "metadata.yaml").exists()  # killed before it could finalize
    log = open_log(out / "bag", recover=True)
    events = list(log.events())
    radar = [e for e in events if isinstance(e, RadarFrame)]
    assert {e.sensor for e in radar} == {"front", "left", "right"}
    assert sum(isinstance(e, WheelSpeeds) for e in events) > 100  # > 2 s at 50 Hz
    assert killed - events[-1].t < 2.0  # at most the last ~second lost (1 s flush period + slack)


def test_sigterm_closes_the_bag_cleanly(tmp_path):
    out = tmp_path / "run"
    proc = _live_subprocess(out)
    try:
        _wait_for_bag(out, proc, 2.0)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "recorded" in stdout and "live " in stderr
    assert (out / "bag" / "metadata.yaml").is_file()
    log = open_log(out / "bag")
    assert log.damage is None and sum(isinstance(e, RadarFrame) for e in log.events()) > 30


def test_live_cli_runs_the_online_slam_pipeline(tmp_path, capsys):
    """`live` feeds the same SlamPipeline an offline run uses: the pose follows the simulated robot
    and the run's outputs (trajectory, map, graph, metrics) are written beside the bag."""
    from mmwave_slam.cli import main
    from mmwave_slam.eval.trajectory import read_tum

    out = tmp_path / "live"
    with HilSimulator(WORLD, ROBOT, 12.0, 5) as hil:
        assert main(["live", "--out", str(out), "--duration", "8", *hil.live_args()]) == 0
        truth = hil.run.trajectory
    for name in ("bag", "trajectory.tum", "odometry.tum", "map.pgm", "map.yaml", "graph.g2o", "metrics.json"):
        assert (out / name).exists(), name
    t, poses = read_tum(out / "trajectory.tum")
    assert len(t) >= 5
    # live time is the run clock, not the simulator's: compare the SLAM speed with the true cruise speed
    slam_speed = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum() / (t[-1] - t[0])
    true_xy = truth.pose_at(np.linspace(3.0, 11.0, 81))[:, :2]
    true_speed = np.linalg.norm(np.diff(true_xy, axis=0), axis=1).sum() / 8.0
    assert slam_speed == pytest.approx(true_speed, rel=0.2)
    assert "pose x" in capsys.readouterr().err
