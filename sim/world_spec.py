"""The world file schema (configs/worlds/*.yaml): walls, obstacles, materials, people, routes.

Validated by pydantic; :func:`mmwave_slam.sim.world.load_world` turns a spec into a :class:`World`.
Units: m and rad, map frame.
"""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from mmwave_slam.configs.robot import Strict

Band = tuple[float, float]
XY = tuple[float, float]


def check_band(band: Band) -> Band:
    """``band`` (z low, z high in m) if low < high, else ValueError."""
    if band[0] >= band[1]:
        raise ValueError(f"z band lower bound {band[0]} must be below upper bound {band[1]}")
    return band


class MaterialSpec(Strict):
    radar_reflectivity: float = Field(ge=0, le=1, description="scales radar detection probability")
    radar_specular: float = Field(ge=0, le=1, description="0 diffuse .. 1 mirror-like")
    lidar_visible: bool


class WallSpec(Strict):
    points: list[XY] = Field(min_length=2, description="polyline vertices, map frame, m")
    material: str
    z: Band = Field((0.0, 2.5), description="m; default 2.5 m: a usual indoor ceiling height")
    closed: bool = False

    @model_validator(mode="after")
    def _band(self) -> "WallSpec":
        check_band(self.z)
        return self


class ObstacleSpec(Strict):
    polygon: list[XY] = Field(min_length=3, description="outline vertices, map frame, m")
    material: str
    z: Band = Field(description="m, e.g. [0.70, 0.75] for a table top")

    @model_validator(mode="after")
    def _band(self) -> "ObstacleSpec":
        check_band(self.z)
        return self


class PersonSpec(Strict):
    path: list[XY] = Field(min_length=2, description="m")
    speed: float = Field(1.2, gt=0, description="m/s; default 1.2 m/s: usual indoor walking speed")
    radius: float = Field(0.25, gt=0, description="m; default 0.25 m: half a shoulder width")
    loop: bool = True


class TruthSpec(Strict):
    """How the true map and clearances are computed."""

    resolution: float = Field(0.05, gt=0, description="m per cell; 0.05 as the thesis gmapping maps")
    z_band: Band = Field((0.0, 2.0), description="m; surfaces in this band count as occupied")
    padding: float = Field(0.5, ge=0, description="m of free border around the world bounds")
    robot_height: float = Field(1.0, gt=0, description="m; walls below it collide (thesis robot + radar mast)")


class WorldSpecBase(Strict):
    """What both world forms (geometry, map image) share: materials, routes, people, truth settings."""

    name: str | None = None
    description: str = ""
    materials: dict[str, MaterialSpec] = {}
    routes: dict[str, list[XY]] = {}
    people: list[PersonSpec] = []
    truth: TruthSpec = TruthSpec()
    ceiling: float | None = Field(None, gt=0, description="m above the floor; None: open above (no returns)")

    @model_validator(mode="after")
    def _routes_long_enough(self) -> "WorldSpecBase":
        for key, pts in self.routes.items():
            if len(pts) < 2:
                raise ValueError(f"route '{key}' needs at least 2 waypoints, got {len(pts)}")
        return self


class GeometryWorldSpec(WorldSpecBase):
    """A world drawn as wall polylines and obstacle polygons."""

    name: str
    walls: list[WallSpec] = []
    obstacles: list[ObstacleSpec] = []
    start: tuple[float, float, float] = Field(description="x m, y m, yaw rad")

    @model_validator(mode="after")
    def _has_geometry(self) -> "GeometryWorldSpec":
        if not self.walls and not self.obstacles:
            raise ValueError("a world needs at least one wall or obstacle")
        return self


class ImageWorldSpec(WorldSpecBase):
    """A ROS map_server map (image + resolution/origin/thresholds) used as a world."""

    image: str
    resolution: float = Field(gt=0, description="m per pixel")
    origin: tuple[float, float, float] = Field(description="pose of the lower-left pixel: x m, y m, yaw rad")
    negate: Literal[0, 1] = 0
    occupied_thresh: float = Field(0.65, ge=0, le=1)
    free_thresh: float = Field(0.196, ge=0, le=1)
    mode: Literal["trinary", "scale"] = "trinary"
    material: str = "concrete"
    z: Band = Field((0.0, 2.5), description="m; default 2.5 m: a usual indoor ceiling height")
    start: tuple[float, float, float] | None = Field(None, description="default: the most open free cell")

    @model_validator(mode="after")
    def _checks(self) -> "ImageWorldSpec":
        check_band(self.z)
        if self.origin[2] != 0.0:
            raise ValueError("rotated map origins (origin yaw != 0) are not supported")
        return self
