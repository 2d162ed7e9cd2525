"""Typed, time-ordered events: the one currency every source yields and every stage reads.

Times are seconds (float64) on the run's single clock. Poses are planar (x, y, yaw) in metres
and radians, REP-103 (x forward, y left, yaw counter-clockwise).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Union

import numpy as np

#: Columns of ``RadarFrame.points``: position in the radar's own frame (m), radial (Doppler)
#: velocity (m/s, positive = moving away from the sensor, as the TI SDK reports it) and SNR (dB).
POINT_COLUMNS = ("x", "y", "z", "doppler", "snr")
X, Y, Z, DOPPLER, SNR = range(5)


def empty_points() -> np.ndarray:
    """An empty N x 5 point array with the ``POINT_COLUMNS`` layout."""
    return np.zeros((0, len(POINT_COLUMNS)), dtype=np.float64)


@dataclass(frozen=True, slots=True, eq=False)
class RadarFrame:
    """One detection frame of one radar.

    ``points`` is N x 5 float64 (``POINT_COLUMNS``) in the radar's own frame ``sensor``.
    ``frame_number`` is the sensor's own counter when it reports one.
    """

    t: float
    sensor: str
    points: np.ndarray
    frame_number: int | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != len(POINT_COLUMNS):
            raise ValueError(f"RadarFrame.points must be N x {len(POINT_COLUMNS)}, got {pts.shape}")
        object.__setattr__(self, "points", pts)


@dataclass(frozen=True, slots=True)
class WheelSpeeds:
    """Wheel angular rates (rad/s, positive drives the robot forward) measured at time ``t``."""

    t: float
    left: float
    right: float


@dataclass(frozen=True, slots=True)
class OdometryPose:
    """A pose from an odometry source (for example CARMEN ODOM), in the ``odom`` frame."""

    t: float
    x: float
    y: float
    yaw: float


@dataclass(frozen=True, slots=True)
class GroundTruthPose:
    """The true pose of ``base_link`` in the ``map`` frame (simulator or corrected log)."""

    t: float
    x: float
    y: float
    yaw: float


@dataclass(frozen=True, slots=True, eq=False)
class LaserScan:
    """A planar range scan (CARMEN FLASER, lidar model) in the frame ``sensor``.

    ``ranges`` in metres (NaN or inf = no return), beam ``i`` at ``angle_min + i * angle_increment``.
    """

    t: float
    sensor: str
    angle_min: float
    angle_increment: float
    ranges: np.ndarray = field(repr=False)


Event = Union[RadarFrame, WheelSpeeds, OdometryPose, GroundTruthPose, LaserScan]


def time_ordered(events: Iterable[Event]) -> Iterator[Event]:
    """Pass events through, raising ``ValueError`` if time ever goes backwards."""
    last = -np.inf
    for event in events:
        if event.t < last:
            raise ValueError(f"time went backwards: {event.t:.6f} s after {last:.6f} s ({type(event).__name__})")
        last = event.t
        yield event


def reorder(events: Iterable[Event], window_s: float, late: Callable[[Event], None]) -> Iterator[Event]:
    """Events sorted by time (s) through a bounded buffer: an event is held until one ``window_s``
    newer has arrived. The output is the stable sort by ``t`` of the input (ties keep arrival order)
    as long as nothing arrives more than ``window_s`` late; such an event would break the order, so
    it is passed to ``late`` (to be counted) and dropped. Nothing is retained after it is yielded."""
    heap: list[tuple[float, int, Event]] = []
    newest, emitted = -np.inf, -np.inf
    for seq, event in enumerate(events):
        if event.t < emitted:
            late(event)
            continue
        heapq.heappush(heap, (event.t, seq, event))
        newest = max(newest, event.t)
        while heap[0][0] < newest - window_s:
            emitted, _, out = heapq.heappop(heap)
            yield out
    while heap:
        yield heapq.heappop(heap)[2]
