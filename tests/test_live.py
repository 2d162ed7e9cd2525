"""The live runner: slow pipeline, ordering, failures at start, the status line and the CLI."""

from __future__ import annotations

import io
import time

import pytest

from mmwave_slam import cli
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.io.events import RadarFrame, WheelSpeeds, empty_points
from mmwave_slam.io.live import LiveError, LiveRunner, load_live_settings
from mmwave_slam.io.logs import open_log
from mmwave_slam.sim.hil import HilSimulator

ROBOT = load_robot("thesis_3radar")
SETTINGS = load_live_settings()


def _runner(hil: HilSimulator, out, **kw) -> LiveRunner:
    return LiveRunner(hil.robot, out, cli_ports={n: p[0] for n, p in hil.ports.items()},
                      data_ports={n: p[1] for n, p in hil.ports.items()}, can_interface=hil.can_interface,
                      can_channel=hil.can_channel, status_stream=io.StringIO(), **kw)


class SlowSink:
    """A pipeline that needs 0.25 s per radar frame (3 radars at 13 Hz need 40 frames/s)."""

    def __init__(self) -> None:
        self.events: list = []
        self.pose = (1.0, 2.0, 0.5)

    def __call__(self, event) -> None:
        self.events.append(event)
        if isinstance(event, RadarFrame):
            time.sleep(0.25)


def test_slow_pipeline_drops_oldest_radar_frames_never_wheels_and_records_all(tmp_path):
    sink = SlowSink()
    settings = SETTINGS.model_copy(update={"sink_max_radar_frames": 4})
    with HilSimulator("thesis_corridor", ROBOT, 3.0, 5) as hil:
        status = _runner(hil, tmp_path / "run", sink=sink, settings=settings).run(8.0, until=hil.finished.is_set)
    radar_sent = sum(len(v) for v in hil.sent_frames.values())
    behind = sum(s.dropped for s in status.radars.values())
    got_radar = [e for e in sink.events if isinstance(e, RadarFrame)]
    got_wheels = [e for e in sink.events if isinstance(e, WheelSpeeds)]
    recorded = list(open_log(tmp_path / "run" / "bag").events())
    rec_radar = sum(isinstance(e, RadarFrame) for e in recorded)
    rec_wheels = [e for e in recorded if isinstance(e, WheelSpeeds)]
    assert rec_radar >= radar_sent - 3  # the recording is complete whatever the pipeline does
    assert behind > 0.5 * rec_radar and len(got_radar) + behind == rec_radar  # every frame delivered or counted
    assert len(got_wheels) == len(rec_wheels) > 100  # wheel ticks are never dropped
    assert [e.t for e in got_wheels] == sorted(e.t for e in got_wheels)
    assert "pose x +1.00 y +2.00 yaw +0.50" in status.line()  # the sink's pose is shown


def test_late_events_are_delivered_and_counted(tmp_path):
    got = []
    runner = LiveRunner(ROBOT, tmp_path / "run", got.append, data_ports={r.name: "/dev/null-none" for r in ROBOT.radars},
                        configure=False, can_interface="virtual", can_channel="test-late", status_stream=io.StringIO())
    with runner:
        now = runner.clock()
        for t in (now - 1.0, now - 3.0, now - 2.0):  # arrive in this order, one window apart
            runner._take(WheelSpeeds(t, 0.1, 0.2), time.monotonic())
            runner.poll()
        runner._take(RadarFrame(now - 2.5, "front", empty_points()), time.monotonic())
        runner.poll()
    assert [e.t for e in got] == [now - 1.0, now - 3.0, now - 2.0, now - 2.5]
    assert runner.late == 3 and runner.delivered == 4


def test_wheel_stamps_do_not_take_the_time_the_drain_spent_before_reading_them(tmp_path):
    """A wheel tick keeps its interface stamp (wall clock -> run clock) however stale the drain's
    ``now`` is: recording the radar frames first, or a thread switch, must not shift it."""
    runner = LiveRunner(ROBOT, tmp_path / "run", data_ports={r.name: "/dev/null-none" for r in ROBOT.radars},
                        configure=False, can_interface="virtual", can_channel="test-stamp", status_stream=io.StringIO())
    with runner:
        sent = time.time() - 0.05
        runner._can.queue.put(WheelSpeeds(sent, 0.1, 0.2))
        runner._drain(time.monotonic() - 0.4)   # as if recording radar frames had taken 0.4 s
    wheels = [e for e in open_log(tmp_path / "run" / "bag").events() if isinstance(e, WheelSpeeds)]
    assert len(wheels) == 1 and runner.can_restamped == 0
    assert wheels[0].t == pytest.approx(sent, abs=2e-3)


def test_missing_ports_and_existing_bag_are_clear_errors(tmp_path):
    robot = ROBOT.model_copy(update={"radars": [r.model_copy(update={"serial": r.serial.model_copy(
        update={"data_port": None})}) for r in ROBOT.radars]})
    with pytest.raises(LiveError, match=r"radar 'front' has no data port.*--radar front=CLI,DATA"):
        LiveRunner(robot, tmp_path)
    with pytest.raises(LiveError, match=r"has no radar \['back'\]"):
        LiveRunner(ROBOT, tmp_path, data_ports={"back": "/dev/ttyUSB9"})
    (tmp_path / "bag").mkdir()
    with pytest.raises(LiveError, match="exists already"):
        LiveRunner(ROBOT, tmp_path, configure=False).start()


def test_no_bus_and_no_radar_keeps_running_with_warnings(tmp_path):
    stream = io.StringIO()
    runner = LiveRunner(ROBOT, tmp_path / "run", data_ports={r.name: str(tmp_path / f"tty_{r.name}") for r in ROBOT.radars},
                        configure=False, can_interface="no_such_interface", status_stream=stream)
    status = runner.run(0.6)
    assert status.wheels_stale and status.wheels.status == "not open"
    assert all(s.status == "stopped" for s in status.radars.values())
    text = stream.getvalue()
    assert "warning: CAN: cannot open CAN bus interface 'no_such_interface'" in text
    assert "warning: radar front: disconnected: cannot open" in text
    assert "no wheels" in text and "front DISCONNECTED" in text
    assert open_log(tmp_path / "run" / "bag").event_list == []  # an empty but valid bag


def test_failing_pipeline_stops_being_fed_but_recording_goes_on(tmp_path):
    def sink(event):
        raise RuntimeError("pipeline bug")

    with HilSimulator("thesis_corridor", ROBOT, 2.0, 6) as hil:
        status = _runner(hil, tmp_path / "run", sink=sink).run(5.0, until=hil.finished.is_set)
    assert status.sink_error == "RuntimeError: pipeline bug"
    assert any("recording continues" in w for w in status.warnings)
    assert sum(isinstance(e, RadarFrame) for e in open_log(tmp_path / "run" / "bag").events()) > 30


def test_cli_live_against_hil_with_no_configure(tmp_path, capsys):
    # 5 s of sensor data for a 1.5 s recording: a cold process (imports, kernel loading) may start the
    # runner a second or two after the simulator has begun to play
    with HilSimulator("thesis_corridor", ROBOT, 5.0, 7, autostart=True) as hil:
        radars = [a for n, (_, data) in hil.ports.items() for a in ("--radar", f"{n}={data}")]  # data port only
        code = cli.main(["live", "--out", str(tmp_path / "run"), "--no-configure", "--duration", "1.5", *radars,
                         "--can-interface", "virtual", "--can-channel", hil.can_channel])
        assert all(not r.cli_lines for r in hil.radars.values())  # nothing was sent to the CLI ports
    assert code == 0 and "recorded" in capsys.readouterr().out
    log = open_log(tmp_path / "run" / "bag")
    assert {e.sensor for e in log.events() if isinstance(e, RadarFrame)} == {"front", "left", "right"}
    assert cli.main(["live", "--out", str(tmp_path / "x"), "--radar", "front:/dev/a"]) == 2
    assert "expected NAME=CLI_PORT,DATA_PORT" in capsys.readouterr().err
