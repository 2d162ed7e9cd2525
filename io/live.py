"""The live runner: every radar and the CAN bus of a robot, recorded and merged into one stream.

:class:`LiveRunner` configures each radar over its CLI port (:func:`~.ti_sensor.configure`),
drains its data port with a :class:`~.ti_sensor.RadarReader` and the CAN bus with a
:class:`~.can_encoders.CanReader`, each in its own thread with its own queue, so no reader ever
waits on the pipeline. The main loop (:meth:`LiveRunner.poll`) records every event to a rosbag2
MCAP bag (:class:`~.bags.BagRecorder`) as soon as it is drained, holds it for a reorder window
and hands the events, time-ordered, to ``sink`` in a separate thread. A slow sink loses the
OLDEST radar frames (counted); wheel ticks are never dropped; an event older than the last
delivered one is still delivered, and counted as ``late``.

Time: one clock per run, seconds since the Unix epoch but advancing with ``time.monotonic()``
(radar frames are stamped on the monotonic clock, CAN frames by the interface on the wall clock;
both are mapped onto the run clock). Numbers come from ``configs/live.yaml`` (:class:`LiveSettings`).
"""

from __future__ import annotations

import heapq
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Callable, Mapping, TextIO

from pydantic import Field

from mmwave_slam.configs import CONFIG_DIR, load_model
from mmwave_slam.configs.robot import Robot, Strict
from mmwave_slam.io import can_encoders as ce
from mmwave_slam.io import ti_sensor
from mmwave_slam.io.bags import BagRecorder, BagWriteError
from mmwave_slam.io.events import Event, RadarFrame, WheelSpeeds
from mmwave_slam.io.live_status import LiveStatus, RateMeter, SensorStatus, can_rejects

SETTINGS_FILE = CONFIG_DIR / "live.yaml"
BAG_NAME = "bag"  # rosbag2 directory inside out_dir
Sink = Callable[[Event], None]


class LiveSettings(Strict):
    """``configs/live.yaml``: see the file for the source of each default."""

    reorder_window_s: float = Field(ge=0)
    poll_period_s: float = Field(gt=0)
    sink_max_radar_frames: int = Field(ge=1)
    rate_window_s: float = Field(gt=0)
    status_tty_period_s: float = Field(gt=0)
    status_plain_period_s: float = Field(gt=0)
    can_silence_timeout_s: float = Field(gt=0)
    can_reopen_backoff_s: tuple[float, float]
    can_time_tolerance_s: float = Field(gt=0)
    record_can_log: bool
    sink_join_timeout_s: float = Field(gt=0)


def load_live_settings(path: str | Path = SETTINGS_FILE) -> LiveSettings:
    """Read and validate the live-runner settings (ConfigError on a bad file)."""
    return load_model(LiveSettings, path)


class LiveError(RuntimeError):
    """The run cannot start: a radar has no port, the bag cannot be created."""


def wall_minus_monotonic(reads: int = 3) -> float:
    """``time.time() - time.monotonic()`` (s) from the tightest of ``reads`` back-to-back clock reads,
    so a thread switch between two reads (up to the 5 ms GIL switch interval, more on a loaded host)
    does not enter the result."""
    best_width, best = float("inf"), 0.0
    for _ in range(reads):
        m0 = time.monotonic()
        wall = time.time()
        m1 = time.monotonic()
        if m1 - m0 < best_width:
            best_width, best = m1 - m0, wall - 0.5 * (m0 + m1)
    return best


class LiveRunner:
    """Runs the robot's sensors live into ``out_dir`` (bag ``out_dir/bag``, CAN frames
    ``out_dir/can.log``) and hands time-ordered events to ``sink``. ``cli_ports`` / ``data_ports``
    ({radar name: port}) and ``can_interface`` / ``can_channel`` override the robot config;
    ``configure=False`` assumes the radars already run their chirp; ``pose_fn`` returns
    (x, y, yaw) for the status line (else ``sink.pose`` if the sink has one). Use as a context
    manager or call :meth:`start`, :meth:`poll` (or :meth:`run`) and :meth:`stop`."""

    def __init__(self, robot: Robot, out_dir: str | Path, sink: Sink | None = None, *,
                 cli_ports: Mapping[str, str] | None = None, data_ports: Mapping[str, str] | None = None,
                 can_interface: str | None = None, can_channel: str | None = None, configure: bool = True,
                 pose_fn: Callable[[], tuple[float, float, float] | None] | None = None,
                 settings: LiveSettings | None = None, serial_settings: ti_sensor.TiSerialSettings | None = None,
                 status_stream: TextIO | None = None, metadata: Mapping | None = None) -> None:
        self.robot, self.out_dir, self.sink, self.pose_fn = robot, Path(out_dir), sink, pose_fn
        self.settings = settings or load_live_settings()
        self.serial_settings = serial_settings or ti_sensor.load_serial_settings()
        self.configure = configure
        self.can_interface, self.can_channel = can_interface, can_channel
        self.stream = status_stream if status_stream is not None else sys.stderr
        self.metadata = dict(metadata or {})
        unknown = sorted((set(cli_ports or {}) | set(data_ports or {})) - {r.name for r in robot.radars})
        if unknown:
            raise LiveError(f"robot '{robot.name}' has no radar {unknown} (has {[r.name for r in robot.radars]})")
        self.ports: dict[str, tuple[str | None, str]] = {}
        for radar in robot.radars:
            cli = (cli_ports or {}).get(radar.name) or radar.serial.cli_port
            data = (data_ports or {}).get(radar.name) or radar.serial.data_port
            if data is None or (configure and cli is None):
                raise LiveError(f"radar '{radar.name}' has no {'data' if data is None else 'CLI'} port: set "
                                f"serial: in the robot config or pass it (--radar {radar.name}=CLI,DATA)")
            self.ports[radar.name] = (cli, data)
        self.warnings: list[str] = []
        self.readers: dict[str, ti_sensor.RadarReader] = {}
        self._rates = {n: RateMeter(self.settings.rate_window_s) for n in [*self.ports, "wheels"]}
        self._radar_state: dict[str, str] = {}
        self._behind = dict.fromkeys(self.ports, 0)
        self._can: ce.CanReader | None = None
        self._can_bus = None
        self._can_logs = 0
        self._can_next_try = 0.0
        self._can_backoff = self.settings.can_reopen_backoff_s[0]
        self._can_state = "not open"
        self._can_totals = {"frames": 0, "rejects": 0}  # of CanReaders that ended (bus lost)
        self.can_restamped = 0
        self._last_wheels: tuple[float, float] | None = None
        self._heap: list[tuple[float, int, Event]] = []
        self._seq = 0
        self._last_delivered = float("-inf")
        self.recorded = self.delivered = self.late = 0
        self._outbox: deque[Event] = deque()
        self._cond = threading.Condition()
        self._sink_thread: threading.Thread | None = None
        self._sink_error = ""
        self._stop = threading.Event()
        self._recorder: BagRecorder | None = None
        self._started = self._stopped = False
        self._next_status = 0.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    # -- clock -------------------------------------------------------------------------------
    def clock(self) -> float:
        """The run clock (s): epoch-aligned at start, advancing with ``time.monotonic()``."""
        return time.monotonic() + self._offset

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "LiveRunner":
        """Create the bag, start the readers, configure the radars, open the CAN bus."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        meta = {"source": "live", "ports": self.ports, "configure": self.configure, **self.metadata}
        try:
            self._recorder = BagRecorder(self.out_dir / BAG_NAME, self.robot, meta).open()
        except BagWriteError as exc:
            raise LiveError(str(exc)) from None
        self._offset = wall_minus_monotonic()
        self._t0 = time.monotonic()
        self._started = True
        for radar in self.robot.radars:  # readers first, so the first frames after sensorStart are kept
            period = self.robot.radar_model(radar.name).frame_period_s
            self.readers[radar.name] = ti_sensor.RadarReader(
                self.ports[radar.name][1], radar.name, baud=radar.serial.data_baud, frame_period_s=period,
                settings=self.serial_settings).start()
        self._open_can()  # before configuring, so no wheel tick is missed meanwhile
        if self.configure:
            for radar in self.robot.radars:
                try:
                    ti_sensor.configure(self.ports[radar.name][0], radar.chirp_path(), baud=radar.serial.cli_baud,
                                        settings=self.serial_settings)
                except ti_sensor.SensorError as exc:
                    self._warn(f"radar {radar.name}: not configured, reading its data port anyway: {exc}")
        if self.sink is not None:
            self._sink_thread = threading.Thread(target=self._sink_loop, name="live-sink", daemon=True)
            self._sink_thread.start()
        return self

    def stop(self) -> LiveStatus:
        """Stop the readers, record and deliver what they still held, close the bag (idempotent)."""
        if not self._started or self._stopped:
            return self.status()
        self._stopped = True
        self._stop.set()
        for reader in self.readers.values():
            reader.close()
        if self._can is not None:
            self._can.stop(timeout=2.0)
        self._drain(time.monotonic())
        self._release(float("inf"))
        if self._can_bus is not None:
            self._can_bus.shutdown()
        if self._sink_thread is not None:
            with self._cond:
                self._cond.notify_all()
            self._sink_thread.join(self.settings.sink_join_timeout_s)
            if self._sink_thread.is_alive():
                self._warn(f"pipeline still busy after {self.settings.sink_join_timeout_s:g} s; "
                           f"{len(self._outbox)} events not delivered")
        assert self._recorder is not None
        self._recorder.close()
        status = self.status()
        self._print(status.line(), final=True)
        return status

    def __enter__(self) -> "LiveRunner":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, duration_s: float | None = None, until: Callable[[], bool] | None = None) -> LiveStatus:
        """Poll until ``duration_s`` s have passed, ``until()`` is true, :meth:`request_stop`, SIGINT
        or SIGTERM; then :meth:`stop` (the bag is closed whatever happens) and return the status."""
        if not self._started:
            self.start()
        old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: self._stop.set())
        end = time.monotonic() + duration_s if duration_s is not None else float("inf")
        try:
            while not self._stop.is_set() and time.monotonic() < end and not (until and until()):
                self.poll()
                self._stop.wait(self.settings.poll_period_s)
        finally:
            status = self.stop()
            for sig, handler in old.items():
                signal.signal(sig, handler)
        return status

    def request_stop(self) -> None:
        """Ask :meth:`run` to finish (thread-safe)."""
        self._stop.set()

    # -- main loop ---------------------------------------------------------------------------
    def poll(self) -> None:
        """One pass: drain every queue into the bag, release events older than the reorder window,
        check sensor health, print the status line when due."""
        now = time.monotonic()
        self._drain(now)
        self._release(now + self._offset - self.settings.reorder_window_s)
        self._check_radars()
        self._check_can(now)
        if now >= self._next_status:
            period = self.settings.status_tty_period_s if self._tty else self.settings.status_plain_period_s
            self._next_status = now + period
            self._print(self.status().line())

    def _take(self, event: Event, now: float) -> None:
        assert self._recorder is not None
        self._recorder.write(event)
        self.recorded += 1
        self._rates["wheels" if isinstance(event, WheelSpeeds) else event.sensor].add(now)
        heapq.heappush(self._heap, (event.t, self._seq, event))
        self._seq += 1

    def _drain(self, now: float) -> None:
        for name, reader in self.readers.items():
            while True:
                try:
                    frame = reader.frames.get_nowait()
                except queue.Empty:
                    break
                self._take(replace(frame, t=frame.t + self._offset), now)
        if self._can is None:
            return
        # run clock minus wall clock, read now: zero unless the wall clock stepped since start. Not from
        # ``now``: recording the radar frames above (and any thread switch) happened after it was read.
        correction = self._offset - wall_minus_monotonic()
        while True:
            try:
                ws = self._can.queue.get_nowait()
            except queue.Empty:
                break
            t = ws.t + correction
            if abs(t - (now + self._offset)) > self.settings.can_time_tolerance_s:
                t, self.can_restamped = now + self._offset, self.can_restamped + 1
            self._last_wheels = (ws.left, ws.right)
            self._take(WheelSpeeds(t, ws.left, ws.right), now)

    def _release(self, until: float) -> None:
        while self._heap and self._heap[0][0] <= until:
            t, _, event = heapq.heappop(self._heap)
            if t < self._last_delivered:
                self.late += 1
            self._last_delivered = max(self._last_delivered, t)
            self.delivered += 1
            if self.sink is not None and not self._sink_error:
                self._offer(event)

    def _offer(self, event: Event) -> None:
        with self._cond:
            self._outbox.append(event)
            if isinstance(event, RadarFrame):
                radar = [i for i, e in enumerate(self._outbox) if isinstance(e, RadarFrame)]
                if len(radar) > self.settings.sink_max_radar_frames:
                    oldest = self._outbox[radar[0]]
                    del self._outbox[radar[0]]
                    self._behind[oldest.sensor] += 1
            self._cond.notify()

    def _sink_loop(self) -> None:
        assert self.sink is not None
        while True:
            with self._cond:
                while not self._outbox and not self._stop.is_set():
                    self._cond.wait(0.1)
                if not self._outbox:
                    return
                event = self._outbox.popleft()
            try:
                self.sink(event)
            except Exception as exc:  # the pipeline failed: keep recording, stop feeding it
                self._sink_error = f"{type(exc).__name__}: {exc}"
                self._warn(f"pipeline failed on {type(event).__name__} at t={event.t:.3f}; recording continues "
                           f"without it: {self._sink_error}")
                with self._cond:
                    self._outbox.clear()
                return

    # -- health ------------------------------------------------------------------------------
    def _check_radars(self) -> None:
        for name, reader in self.readers.items():
            state, before = reader.status, self._radar_state.get(name, "starting")
            if state == before:
                continue
            self._radar_state[name] = state
            if state in ("silent", "disconnected", "failed"):
                self._warn(f"radar {name}: {state}{': ' + reader.error if reader.error and state != 'silent' else ''}"
                           f"; keeping on with the others")
            elif state == "running" and before in ("silent", "disconnected"):
                self._warn(f"radar {name}: back ({before} before)")

    def _open_can(self) -> None:
        enc = self.robot.encoders
        try:
            bus = ce.open_bus(enc, channel=self.can_channel, interface=self.can_interface)
        except ce.CanBusError as exc:
            self._can_state = "not open"
            self._warn(f"CAN: {exc}; radars keep recording, wheels stale, retrying in {self._can_backoff:g} s")
            self._can_next_try = time.monotonic() + self._can_backoff
            self._can_backoff = min(2 * self._can_backoff, self.settings.can_reopen_backoff_s[1])
            return
        log = None
        if self.settings.record_can_log:
            log = self.out_dir / ("can.log" if self._can_logs == 0 else f"can.{self._can_logs}.log")
            self._can_logs += 1
        self._can_bus, self._can_state = bus, "starting"
        self._can = ce.CanReader(bus, enc.protocol, self.robot.drive, log_path=log,
                                 silence_timeout=self.settings.can_silence_timeout_s)
        self._can.start()
        self._can_backoff = self.settings.can_reopen_backoff_s[0]

    def _check_can(self, now: float) -> None:
        if self._can is None:
            if now >= self._can_next_try and not self._stop.is_set():
                self._open_can()
            return
        st = self._can.stats()
        if st.status != self._can_state:
            if st.status in ("silent", "bus_error"):
                self._warn(f"CAN: {st.status}{': ' + st.error if st.error else ''}; wheels stale, radars keep recording")
            elif st.status == "running" and self._can_state in ("silent", "not open"):
                self._warn("CAN: wheel frames flowing again")
            self._can_state = st.status
        if st.status == "bus_error":
            self._can_totals["frames"] += st.frames
            self._can_totals["rejects"] += can_rejects(st)
            self._can.stop(timeout=1.0)
            if self._can_bus is not None:
                self._can_bus.shutdown()
            self._can, self._can_bus = None, None
            self._can_next_try = now + self._can_backoff

    @property
    def wheels_stale(self) -> bool:
        """True unless wheel frames are arriving now (bus open, not silent, not failed)."""
        return self._can is None or self._can.stats().status != "running"

    def status(self) -> LiveStatus:
        """A snapshot of every sensor's health and the stream counters."""
        now = time.monotonic()
        radars = {}
        for name, reader in self.readers.items():
            s = reader.stats()
            radars[name] = SensorStatus(s["status"], self._rates[name].hz(now), self._rates[name].count,
                                        s["dropped_oldest"] + self._behind[name], sum(s["frames_bad"].values()),
                                        s["error"])
        st = self._can.stats() if self._can is not None else None
        rejects = self._can_totals["rejects"] + (can_rejects(st) if st else 0)
        wheels = SensorStatus(st.status if st else self._can_state, self._rates["wheels"].hz(now),
                              self._rates["wheels"].count, 0, rejects, (st.error or "") if st else "")
        return LiveStatus(now - self._t0 if self._started else 0.0, radars, wheels, self.wheels_stale,
                          self._last_wheels, self.recorded, self.delivered, self.late, self._pose(),
                          self._sink_error, list(self.warnings))

    def _pose(self) -> tuple[float, float, float] | None:
        source = self.pose_fn or getattr(self.sink, "pose", None)
        try:
            value = source() if callable(source) else source
            return None if value is None else tuple(float(v) for v in value)[:3]  # type: ignore[return-value]
        except Exception:  # a pose that cannot be read is not shown; the run goes on
            return None

    # -- output ------------------------------------------------------------------------------
    def _print(self, line: str, final: bool = False) -> None:
        if self._tty:
            self.stream.write("\r\x1b[2K" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        self.stream.write(("\r\x1b[2K" if self._tty else "") + f"warning: {text}\n")
        self.stream.flush()
