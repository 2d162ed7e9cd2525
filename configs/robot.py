"""The robot description: drive geometry, encoders on CAN, radars and their extrinsics.

Loaded from ``configs/robots/<name>.yaml`` (or any path) with :func:`load_robot`. Frames follow
REP-103; the extrinsic of a radar is the pose of its frame in ``base_link``.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mmwave_slam.configs import CONFIG_DIR, load_model, resolve


class Strict(BaseModel):
    """Base of every config model: unknown keys are errors, models are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose3(Strict):
    """A pose in a parent frame: translation (m) and roll/pitch/yaw (rad, applied z-y-x)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    def matrix(self) -> np.ndarray:
        """4 x 4 homogeneous transform parent <- child."""
        cr, sr = np.cos(self.roll), np.sin(self.roll)
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        cy, sy = np.cos(self.yaw), np.sin(self.yaw)
        rot = np.array([
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ])
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = (self.x, self.y, self.z)
        return out


class Drive(Strict):
    """Differential drive. Wheel rates in rad/s are motor rpm * 2 pi / 60 / gear_ratio."""

    wheel_radius: float = Field(gt=0, description="m")
    wheel_base: float = Field(gt=0, description="distance between the wheel contact points, m")
    gear_ratio: float = Field(gt=0, description="motor turns per wheel turn")
    motor_max_rpm: float = Field(gt=0)
    max_speed: float = Field(gt=0, description="m/s the scenarios may command")
    max_yaw_rate: float = Field(gt=0, description="rad/s")
    max_acceleration: float = Field(gt=0, description="m/s^2")
    footprint: list[tuple[float, float]] = Field(min_length=3, description="polygon in base_link, m")


class CanProtocol(Strict):
    """How wheel speeds travel on the CAN(-FD) bus. Arbitration id = (device_id << id_shift) | message_id.

    Each frame's data is ``payload_length`` bytes, then CRC-32 of them, their one's complement,
    and CRC-32 of the complement. rpm fields are little-endian int16 at the given byte offsets,
    multiplied by the sign so that positive drives the robot forward.
    """

    device_id: int = Field(ge=0)
    message_id: int = Field(ge=0)
    id_shift: int = Field(6, ge=0, le=28)
    payload_length: int = Field(gt=0, le=64)
    left_rpm_offset: int = Field(ge=0)
    right_rpm_offset: int = Field(ge=0)
    left_sign: Literal[-1, 1]
    right_sign: Literal[-1, 1]

    @model_validator(mode="after")
    def _fields_fit(self) -> "CanProtocol":
        for name in ("left_rpm_offset", "right_rpm_offset"):
            if getattr(self, name) + 2 > self.payload_length:
                raise ValueError(f"{name} {getattr(self, name)} + 2 bytes exceeds payload_length {self.payload_length}")
        return self

    @property
    def arbitration_id(self) -> int:
        return (self.device_id << self.id_shift) | self.message_id


class Encoders(Strict):
    rate_hz: float = Field(gt=0, description="wheel-speed messages per second")
    interface: str = Field("socketcan", description="python-can interface: socketcan, virtual, slcan, pcan, ...")
    channel: str = "can0"
    fd: bool = True
    bitrate: int | None = None
    data_bitrate: int | None = None
    protocol: CanProtocol


class Serial(Strict):
    cli_port: str | None = None
    data_port: str | None = None
    cli_baud: int = 115200
    data_baud: int = 921600


class Radar(Strict):
    """One radar: where it is mounted, which chirp file it runs, what part of its data is kept."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    chirp: str = Field(description="chirp .cfg file, relative to configs/ or absolute")
    swap_azimuth_elevation: bool = Field(False, description="sensor mounted rotated 90 deg about boresight")
    mount: Pose3 = Field(description="pose of the radar in the radar base frame")
    range_window: tuple[float, float] = Field(description="m, kept after detection (thesis pointcloud_to_laserscan)")
    height_band: tuple[float, float] = Field(description="m above the floor (base_link z), kept for planar mapping")
    topic: str | None = Field(None, description="PointCloud2 topic in bags")
    serial: Serial = Serial()

    @field_validator("range_window", "height_band")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] >= value[1]:
            raise ValueError(f"lower bound {value[0]} must be below upper bound {value[1]}")
        return value

    def chirp_path(self) -> Path:
        path = Path(self.chirp)
        return path if path.is_absolute() else CONFIG_DIR / path


class Laser(Strict):
    """A planar laser scanner (CARMEN logs): mount in base_link, kept range window and field of view.

    ``publish``: yield its LaserScan events; false when the scans only feed the degradation to the
    robot's radars (``carmen_as_radar``).
    """

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    mount: Pose3 = Field(Pose3(), description="pose of the laser in base_link")
    range_window: tuple[float, float] = Field(description="m; readings outside are no return (inf)")
    fov: float = Field(3.141592653589793, gt=0, le=6.2832, description="rad spanned by a FLASER scan")
    publish: bool = True

    @field_validator("range_window")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] >= value[1]:
            raise ValueError(f"lower bound {value[0]} must be below upper bound {value[1]}")
        return value


class Topics(Strict):
    wheel_speeds: str = "/wheel_speeds"
    ground_truth: str = "/ground_truth"
    odometry: str = "/odom"


class Robot(Strict):
    """A complete robot description (``configs/robots/*.yaml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, ignored_types=(cached_property,))

    name: str
    description: str = ""
    drive: Drive
    encoders: Encoders | None = Field(None, description="None: no CAN wheel encoders (log replay robots)")
    radar_base: Pose3 = Field(Pose3(), description="pose of the radar base in base_link")
    radars: list[Radar] = Field(default_factory=list)
    lasers: list[Laser] = Field(default_factory=list, description="planar lasers (CARMEN logs)")
    topics: Topics = Topics()
    slam_config: str = Field("slam.yaml", description="SLAM profile suited to this robot's sensors: a file in "
                             "configs/ or a path; `run` and `compare` use it when no --config is given")

    @model_validator(mode="after")
    def _has_a_sensor(self) -> "Robot":
        if not self.radars and not self.lasers:
            raise ValueError("a robot needs at least one radar or laser")
        names = [r.name for r in self.radars] + [s.name for s in self.lasers]
        if len(set(names)) != len(names):
            raise ValueError(f"sensor names must be unique, got {names}")
        return self

    @field_validator("radars")
    @classmethod
    def _unique_names(cls, radars: list[Radar]) -> list[Radar]:
        names = [r.name for r in radars]
        if len(set(names)) != len(names):
            raise ValueError(f"radar names must be unique, got {names}")
        return radars

    def require_encoders(self, purpose: str) -> Encoders:
        """The CAN encoder description, or a ConfigError saying ``purpose`` needs one."""
        if self.encoders is None:
            from mmwave_slam.configs import ConfigError

            raise ConfigError(f"robot '{self.name}' has no CAN wheel encoders (no 'encoders:' section), "
                              f"which {purpose} needs")
        return self.encoders

    def radar(self, name: str) -> Radar:
        for radar in self.radars:
            if radar.name == name:
                return radar
        raise KeyError(f"robot '{self.name}' has no radar '{name}' (has {[r.name for r in self.radars]})")

    def laser(self, name: str) -> Laser:
        for laser in self.lasers:
            if laser.name == name:
                return laser
        raise KeyError(f"robot '{self.name}' has no laser '{name}' (has {[s.name for s in self.lasers]})")

    def extrinsic(self, name: str) -> np.ndarray:
        """4 x 4 transform base_link <- radar ``name``."""
        return self.radar_base.matrix() @ self.radar(name).mount.matrix()

    def radar_model(self, name: str):
        """The :class:`~mmwave_slam.io.ti_chirp.RadarModel` derived from the radar's chirp file."""
        from mmwave_slam.io.ti_chirp import load_chirp_config, radar_model

        radar = self.radar(name)
        return radar_model(load_chirp_config(radar.chirp_path()), radar.swap_azimuth_elevation)


def load_robot(name_or_path: str | Path) -> Robot:
    """Load a robot by name (``thesis_3radar``) or path; raises ConfigError on any problem."""
    return load_model(Robot, resolve(name_or_path, "robots"))
