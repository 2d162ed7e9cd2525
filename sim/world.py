"""Simulated worlds: walls, obstacles, materials, routes and people, loaded from YAML.

A world is a set of vertical wall rectangles (a 2-D segment in the map frame extruded over a z band)
with a material each. It is written either as polylines and polygons (``configs/worlds/*.yaml``, see
docs/worlds.md) or as a ROS map_server image whose occupied cells become walls. The sensor models
ray-cast against it (:meth:`World.raycast`); the map metrics rasterize it (:meth:`World.occupancy`).
Map frame, SI units, REP-103 (x forward, y left, z up, yaw CCW).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

from mmwave_slam.configs import CONFIG_DIR, ConfigError, read_yaml, resolve, validate
from mmwave_slam.sim.world_spec import (Band, GeometryWorldSpec, ImageWorldSpec, MaterialSpec, TruthSpec,
                                        WorldSpecBase, check_band)
from mmwave_slam.sim.raycast import (RayHits, cast_ray_groups, cast_rays, cull_segments, grid_edges,
                                     point_segment_distance, rasterize_segments)

__all__ = ["Material", "Person", "RayHits", "World", "load_world", "sample_polyline"]

MATERIALS_FILE = CONFIG_DIR / "materials.yaml"
# Rays x segments (or points x segments) evaluated at once; bounds the temporary arrays to ~100 MB.
_MAX_PAIRS = 1_000_000
# Rays are cast origin by origin (azimuth-sorted kernel) when runs of consecutive rays with one origin
# are at least this long on average; below it the per-origin Python overhead beats the N x M kernel.
_MIN_RAYS_PER_ORIGIN = 32
# Origins cast together by the azimuth-sorted kernel at most: keeps its (origin, segment) table within
# _MAX_PAIRS and its float keys (origin * 16 + azimuth) far more precise than its 1e-9 rad padding.
_MAX_GROUPS = 1024


# --- runtime types -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Material:
    """Surface properties used by the sensor models (see configs/materials.yaml)."""

    name: str
    radar_reflectivity: float
    radar_specular: float
    lidar_visible: bool


@dataclass(frozen=True)
class Person:
    """A person walking ``path`` (K,2) m at ``speed`` m/s, a vertical cylinder of ``radius`` m."""

    path: np.ndarray
    speed: float
    radius: float
    loop: bool


@dataclass(frozen=True, eq=False)
class World:
    """Walls and obstacle edges as vertical rectangles in the map frame (SI units)."""

    name: str
    segments: np.ndarray            # (M,4) x0,y0,x1,y1, m
    z_band: np.ndarray              # (M,2) zmin,zmax, m
    material: np.ndarray            # (M,) index into materials
    materials: list[Material]
    start: np.ndarray               # (3,) x m, y m, yaw rad
    routes: dict[str, np.ndarray]   # name -> (K,2) waypoints, m
    people: list[Person]
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of the segments, m
    description: str = ""
    truth: TruthSpec = field(default_factory=TruthSpec)
    ceiling: float | None = None    # m above the floor (z = 0); None: no ceiling

    def material_index(self, name: str) -> int:
        """Index of material ``name`` in :attr:`materials` (KeyError listing the known names)."""
        for k, mat in enumerate(self.materials):
            if mat.name == name:
                return k
        raise KeyError(f"world '{self.name}' has no material '{name}' (has {[m.name for m in self.materials]})")

    def raycast(self, origins: np.ndarray, directions: np.ndarray, max_range: float | np.ndarray,
                extra_segments: np.ndarray | None = None, extra_z: np.ndarray | None = None,
                skip_materials: np.ndarray | None = None, extra_material: np.ndarray | None = None,
                mask: Callable[[np.ndarray], np.ndarray] | None = None) -> RayHits:
        """Nearest hit of each 3-D ray (origins (N,3) m, unit directions (N,3), map frame).

        A wall is hit only where the ray's height lies inside the wall's z band. ``max_range`` (m) is a
        scalar or (N,). ``extra_segments`` (E,4) with ``extra_z`` (E,2) are added for this call (e.g.
        people); their hit indices are offset by ``len(self.segments)``. ``skip_materials`` lists
        material indices the rays pass through (lidar: glass); extras have a material only when
        ``extra_material`` (E,) is given. ``mask(indices) -> bool`` may drop further segments by
        global index (True = keep).
        """
        origins = np.asarray(origins, dtype=float).reshape(-1, 3)
        directions = np.asarray(directions, dtype=float).reshape(-1, 3)
        n = len(origins)
        if directions.shape != origins.shape:
            raise ValueError(f"origins {origins.shape} and directions {directions.shape} must both be (N,3)")
        if n and np.max(np.abs(np.einsum("ij,ij->i", directions, directions) - 1.0)) > 1e-6:
            raise ValueError("directions must be unit vectors")
        max_range = np.broadcast_to(np.asarray(max_range, dtype=float), (n,))
        segs, zb, mats = self._with_extras(extra_segments, extra_z, extra_material)
        keep = np.ones(len(segs), dtype=bool)
        if skip_materials is not None and len(skip_materials):
            keep &= ~np.isin(mats, np.asarray(skip_materials))
        if mask is not None:
            keep &= np.asarray(mask(np.arange(len(segs))), dtype=bool)
        rng = np.full(n, np.inf)
        seg = np.full(n, -1, dtype=np.int64)
        inc = np.full(n, np.nan)
        if n == 0:
            return RayHits(rng, seg, inc, np.full((0, 3), np.nan))
        kept = np.flatnonzero(keep)
        for rays, edges in _ray_batches(origins, len(kept)):
            o, d, r = origins[rays], directions[rays], max_range[rays]
            local = kept[cull_segments(segs[kept], zb[kept], o, d, r)]
            if edges is not None:
                found = cast_ray_groups(o[edges[:-1]], edges, segs[local], zb[local], d, r)
            else:
                found = cast_rays(segs[local], zb[local], o, d, r)
            rng[rays], s, inc[rays] = found
            seg[rays] = np.where(s >= 0, local[np.maximum(s, 0)] if len(local) else -1, -1)
        point = origins + directions * np.where(np.isfinite(rng), rng, np.nan)[:, None]
        return RayHits(rng, seg, inc, point)

    def _with_extras(self, extra_segments, extra_z, extra_material):
        if extra_segments is None or len(extra_segments) == 0:
            return self.segments, self.z_band, self.material
        extra = np.asarray(extra_segments, dtype=float).reshape(-1, 4)
        if extra_z is None:
            raise ValueError("extra_segments need extra_z (E,2): the z band of each extra segment")
        ez = np.broadcast_to(np.asarray(extra_z, dtype=float), (len(extra), 2))
        em = (np.full(len(extra), -1, dtype=np.int64) if extra_material is None
              else np.broadcast_to(np.asarray(extra_material, dtype=np.int64), (len(extra),)))
        return (np.vstack([self.segments, extra]), np.vstack([self.z_band, ez]),
                np.concatenate([self.material, em]))

    def grid_frame(self, resolution: float | None = None, padding: float | None = None
                   ) -> tuple[tuple[int, int], tuple[float, float]]:
        """Shape (H,W) and origin (x0,y0) m of the grid covering :attr:`bounds` plus ``padding``."""
        res = self.truth.resolution if resolution is None else resolution
        pad = self.truth.padding if padding is None else padding
        xmin, ymin, xmax, ymax = self.bounds
        origin = (xmin - pad, ymin - pad)
        shape = (int(np.ceil((ymax - ymin + 2 * pad) / res)) + 1, int(np.ceil((xmax - xmin + 2 * pad) / res)) + 1)
        return shape, origin

    def occupancy(self, resolution: float | None = None, z_band: Band | None = None,
                  padding: float | None = None) -> tuple[np.ndarray, tuple[float, float]]:
        """True map: bool grid (H,W), rows = y, of cells crossed by a surface overlapping ``z_band`` (m),
        and the map-frame corner (x0,y0) m of cell (0,0); cell (i,j) centre = origin + ((j+.5)res, (i+.5)res).
        Defaults come from the world's ``truth`` settings."""
        res = self.truth.resolution if resolution is None else resolution
        band = self.truth.z_band if z_band is None else check_band(tuple(z_band))
        shape, origin = self.grid_frame(res, padding)
        sel = (self.z_band[:, 0] <= band[1]) & (self.z_band[:, 1] >= band[0])
        return rasterize_segments(self.segments[sel], origin, res, shape), origin

    def free_space(self, resolution: float | None = None, z_band: Band | None = None,
                   padding: float | None = None) -> np.ndarray:
        """Bool grid (same frame as :meth:`occupancy`) of the free cells 4-connected to the start cell."""
        occ, origin = self.occupancy(resolution, z_band, padding)
        res = self.truth.resolution if resolution is None else resolution
        i, j = (int(np.floor((self.start[1] - origin[1]) / res)), int(np.floor((self.start[0] - origin[0]) / res)))
        if occ[i, j]:
            raise ValueError(f"world '{self.name}': the start {self.start[:2].tolist()} lies on a wall cell")
        labels, _ = ndimage.label(~occ)
        return labels == labels[i, j]

    def clearance(self, xy: np.ndarray, z_band: Band | None = None) -> np.ndarray:
        """(N,) distance (m) from each map-frame point (N,2) to the nearest segment whose z band touches
        ``z_band`` (default 0..truth.robot_height): what the robot body could collide with."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        band = (0.0, self.truth.robot_height) if z_band is None else check_band(tuple(z_band))
        sel = (self.z_band[:, 0] <= band[1]) & (self.z_band[:, 1] >= band[0])
        segs = self.segments[sel]
        out = np.full(len(xy), np.inf)
        if len(segs) == 0:
            return out
        chunk = max(1, _MAX_PAIRS // len(segs))
        for a in range(0, len(xy), chunk):
            out[a:a + chunk] = point_segment_distance(xy[a:a + chunk], segs).min(axis=1)
        return out


def _ray_batches(origins: np.ndarray, n_segments: int) -> list[tuple[slice, np.ndarray | None]]:
    """Split rays into batches for the kernels. When runs of consecutive rays sharing one origin
    (sensor frames) are long enough on average, a batch is a set of whole runs, cast together by the
    azimuth-sorted kernel; its run edges (relative to the batch) come along. Else the batches are
    chunks bounded by _MAX_PAIRS for the N x M kernel (edges None)."""
    n = len(origins)
    change = np.flatnonzero(np.any(origins[1:] != origins[:-1], axis=1)) + 1
    if n >= _MIN_RAYS_PER_ORIGIN * (len(change) + 1):
        edges = np.concatenate([[0], change, [n]])
        per_batch = max(1, min(_MAX_GROUPS, _MAX_PAIRS // max(n_segments, 1)))
        cuts = edges[::per_batch].tolist() + ([n] if (len(edges) - 1) % per_batch else [])
        return [(slice(a, b), edges[(edges >= a) & (edges <= b)] - a) for a, b in zip(cuts[:-1], cuts[1:])]
    chunk = max(1, _MAX_PAIRS // max(n_segments, 1))
    return [(slice(a, min(n, a + chunk)), None) for a in range(0, n, chunk)]


def sample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Points (K',2) every <= ``step`` m along the polyline ``points`` (K,2), vertices included."""
    pts = np.asarray(points, dtype=float)
    seg_len = np.hypot(*np.diff(pts, axis=0).T)
    counts = np.maximum(np.ceil(seg_len / step).astype(np.int64), 1)
    idx = np.repeat(np.arange(len(seg_len)), counts)
    frac = (np.arange(counts.sum()) - (np.cumsum(counts) - counts)[idx]) / counts[idx]
    out = pts[idx] + frac[:, None] * (pts[idx + 1] - pts[idx])
    return np.vstack([out, pts[-1:]])


# --- loading -------------------------------------------------------------------------------------

def load_world(name_or_path: str | Path) -> World:
    """Load a world by name (``thesis_corridor``) or path: a geometry YAML or a map_server YAML
    (with an ``image:`` key). Raises ConfigError naming the file and key on any problem."""
    path = resolve(name_or_path, "worlds")
    if path == MATERIALS_FILE.resolve():
        raise ConfigError(f"{path}: this is the built-in material table, not a world")
    data = read_yaml(path)
    if "image" in data:
        spec = validate(ImageWorldSpec, data, str(path))
        return _image_world(spec, path)
    spec = validate(GeometryWorldSpec, data, str(path))
    return _geometry_world(spec, path)


def _material_table(spec: WorldSpecBase, path: Path) -> tuple[list[Material], dict[str, int]]:
    raw = read_yaml(MATERIALS_FILE)
    table = {k: validate(MaterialSpec, v, f"{MATERIALS_FILE}: {k}") for k, v in raw.items()}
    table.update(spec.materials)
    mats = [Material(name=k, **v.model_dump()) for k, v in table.items()]
    return mats, {m.name: k for k, m in enumerate(mats)}


def _material_of(name: str, index: dict[str, int], path: Path, key: str) -> int:
    if name not in index:
        raise ConfigError(f"invalid configuration\n{path}: {key}: unknown material '{name}' "
                          f"(known: {', '.join(index)}; add it under 'materials:')")
    return index[name]


def _finish(spec: WorldSpecBase, path: Path, segs: list[np.ndarray], bands: list[np.ndarray],
            mats: list[np.ndarray], materials: list[Material], start: np.ndarray, name: str) -> World:
    segments = np.vstack(segs) if segs else np.zeros((0, 4))
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1])
    ok = length > 0                                   # repeated vertices give empty segments: drop them
    segments = segments[ok]
    xy = segments.reshape(-1, 2)
    bounds = (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
    return World(
        name=name, segments=segments, z_band=np.vstack(bands)[ok], material=np.concatenate(mats)[ok],
        materials=materials, start=np.asarray(start, dtype=float),
        routes={k: np.asarray(v, dtype=float) for k, v in spec.routes.items()},
        people=[Person(np.asarray(p.path, dtype=float), p.speed, p.radius, p.loop) for p in spec.people],
        bounds=bounds, description=spec.description, truth=spec.truth, ceiling=spec.ceiling)


def _geometry_world(spec: GeometryWorldSpec, path: Path) -> World:
    materials, index = _material_table(spec, path)
    segs, bands, mats = [], [], []
    shapes = [(f"walls.{k}", w.points + (w.points[:1] if w.closed else []), w.material, w.z)
              for k, w in enumerate(spec.walls)]
    shapes += [(f"obstacles.{k}", o.polygon + o.polygon[:1], o.material, o.z)
               for k, o in enumerate(spec.obstacles)]
    for key, pts, material, band in shapes:
        p = np.asarray(pts, dtype=float)
        segs.append(np.hstack([p[:-1], p[1:]]))
        bands.append(np.tile(band, (len(p) - 1, 1)))
        mats.append(np.full(len(p) - 1, _material_of(material, index, path, f"{key}.material")))
    return _finish(spec, path, segs, bands, mats, materials, np.asarray(spec.start), spec.name)


def read_pgm(path: Path) -> np.ndarray:
    """Pixels (H,W) of a binary (P5) or ASCII (P2) PGM file, row 0 at the top of the image."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read image: {exc}") from None
    tokens, pos = [], 0
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos:pos + 1].isspace():
            pos += 1
        if raw[pos:pos + 1] == b"#":
            pos = raw.find(b"\n", pos) + 1 or len(raw)
            continue
        end = pos
        while end < len(raw) and not raw[end:end + 1].isspace():
            end += 1
        if end == pos:
            raise ConfigError(f"{path}: truncated PGM header")
        tokens.append(raw[pos:end])
        pos = end
    magic, (w, h, maxval) = tokens[0], (int(t) for t in tokens[1:])
    if magic == b"P5":
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        body = raw[pos + 1:pos + 1 + w * h * dtype.itemsize]
        if len(body) != w * h * dtype.itemsize:
            raise ConfigError(f"{path}: PGM body has {len(body)} bytes, header says {w}x{h}")
        pix = np.frombuffer(body, dtype=dtype).reshape(h, w)
    elif magic == b"P2":
        pix = np.array(raw[pos:].split(), dtype=np.int64)
        if pix.size != w * h:
            raise ConfigError(f"{path}: PGM has {pix.size} values, header says {w}x{h}")
        pix = pix.reshape(h, w)
    else:
        raise ConfigError(f"{path}: not a PGM image (magic {magic!r}); use P5/P2 PGM")
    return pix.astype(np.float64) / maxval


def _image_world(spec: ImageWorldSpec, path: Path) -> World:
    materials, index = _material_table(spec, path)
    mat = _material_of(spec.material, index, path, "material")
    image = Path(spec.image) if Path(spec.image).is_absolute() else path.parent / spec.image
    pix = np.flipud(read_pgm(image))                        # row 0 = lowest y, as the map frame
    occ_prob = pix if spec.negate else 1.0 - pix            # map_server: p = (255 - v) / 255
    occupied = occ_prob > spec.occupied_thresh
    if not occupied.any():
        raise ConfigError(f"{path}: image {image.name} has no occupied cell (occupied_thresh {spec.occupied_thresh})")
    origin = (spec.origin[0], spec.origin[1])
    segs = grid_edges(occupied, origin, spec.resolution)
    if spec.start is None:
        free = occ_prob < spec.free_thresh
        dist = ndimage.distance_transform_edt(free)
        i, j = np.unravel_index(np.argmax(dist), dist.shape)
        start = np.array([origin[0] + (j + 0.5) * spec.resolution, origin[1] + (i + 0.5) * spec.resolution, 0.0])
    else:
        start = np.asarray(spec.start, dtype=float)
    return _finish(spec, path, [segs], [np.tile(spec.z, (len(segs), 1))], [np.full(len(segs), mat)],
                   materials, start, spec.name or path.stem)
