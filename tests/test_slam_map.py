"""SlamMap keeps nothing per keyframe in RAM (its rows spill, the grid draws statelessly), and a map read
periodically during a run equals the keyframe-id grid driven the same way, and the read-once map when
every move is re-drawn (issue 7)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from mmwave_slam.eval.memory_probe import owner_bytes
from mmwave_slam.frontend.scan import MergedScan
from mmwave_slam.mapping.config import load_mapping_config
from mmwave_slam.mapping.grid import OccupancyGrid
from mmwave_slam.mapping.slam_map import SlamMap, _rays

RES = 0.05


def _scan(rng: np.random.Generator, n: int = 40) -> MergedScan:
    ang = rng.uniform(-1.2, 1.2, n)
    r = rng.uniform(0.8, 3.0, n)
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, 0.5)])
    moving = rng.random(n) < 0.1
    return MergedScan(0.0, pts, np.tile([0.3, 0.0, 0.5], (n, 1)), np.zeros(n, dtype=int), np.zeros(n), moving)


def _corridor(n: int, seed: int = 1) -> tuple[list, dict]:
    """n keyframe scans and poses going back and forth in a 4 m x 2 m box (the grid stops growing)."""
    rng = np.random.default_rng(seed)
    scans = [_scan(rng) for _ in range(n)]
    s = np.arange(n) * 0.25
    poses = {k: np.array([2.0 - 2.0 * np.cos(s[k] / 2.0), 0.5 * np.sin(s[k]), 0.3 * np.sin(s[k] / 3.0)])
             for k in range(n)}
    return scans, poses


def _notify(k: int, poses: dict) -> dict:
    """The pose notification after keyframe k (every 5th): every key so far moves, by 3 cm or 3 mm."""
    shift = np.array([0.03, -0.02, 0.01]) if k % 10 == 4 else np.array([0.003, 0.0, 0.0005])
    for j in range(k + 1):
        poses[j] = poses[j] + shift * (1 + j % 3)
    return {j: poses[j].copy() for j in range(k + 1)}


def _feed(n: int, every: int, chunk: int = 4096, config=None, probe_at=()):
    """A SlamMap attached to a stand-in pipeline fed n keyframes with a pose notification every 5,
    its grid read every ``every`` keyframes (0: once at the end). Returns the map, the final poses and
    the map's bytes (memory_probe, without the grid array) after each keyframe count in ``probe_at``."""
    scans, poses = _corridor(n)
    pipe = SimpleNamespace(on_keyframe=[], on_poses_changed=[], keyframe_scan=lambda k: scans[k])
    smap = SlamMap(config or load_mapping_config(), chunk=chunk).attach(pipe)
    held = {}
    for k in range(n):
        smap.on_keyframe(SimpleNamespace(key=k, pose=poses[k].copy(), keyframe=None))
        if k % 5 == 4:
            smap.on_poses_changed(_notify(k, poses))
        if every and k % every == every - 1:
            _ = smap.grid
        if k + 1 in probe_at:
            grid = smap.grid
            held[k + 1] = owner_bytes({"map": smap}, stop=[pipe])["map"] - grid._sum.nbytes
    return smap, poses, scans, held


def test_map_holds_no_per_keyframe_objects_when_read_during_the_run():
    smap, _, _, held = _feed(400, 10, chunk=16, probe_at=(100, 400))
    grid = smap.grid
    assert grid.keyframe_ids == [] and not vars(grid).get("_keyframes")     # drawn statelessly
    assert len(smap) == 400 and smap._rows.ram_base > 0 and smap.scans == {}
    # 300 more keyframes drawn (and re-drawn): the map's RAM beyond the grid array did not grow
    # (the keyframe-id grid held ~300 B a keyframe: ~90 kB here)
    assert abs(held[400] - held[100]) < 2048, held


def test_periodically_read_map_equals_the_keyframe_id_grid_driven_alike():
    """The reference is OccupancyGrid's keyframe-id API driven as the map used to drive it: at each
    read, update_poses for the keys notified since, then integrate_source for the new ones."""
    n, every = 60, 10
    cfg = load_mapping_config()
    smap, _, scans, _ = _feed(n, every, chunk=8)
    got = smap.grid
    ref, pending, newest = OccupancyGrid(cfg.grid), set(), {}
    _, poses = _corridor(n)
    redrawn = 0
    for k in range(n):
        newest[k] = poses[k].copy()
        if k % 5 == 4:
            newest.update(_notify(k, poses))
            pending |= {j for j in range(k + 1) if j in ref.keyframe_ids}
        if k % every == every - 1 or k == n - 1:
            redrawn += len(ref.update_poses({j: newest[j] for j in sorted(pending)}))
            for j in range(n):
                if j in newest and j not in ref.keyframe_ids:
                    if cfg.grid.skip_moving:
                        ref.dropped["moving"] += int(np.count_nonzero(scans[j].moving))
                    ref.integrate_source(newest[j], lambda j=j: _rays(scans[j], cfg), cfg.grid.radar, j)
            pending = set()
    assert redrawn > 0 and (smap.redrawn, smap.draws) == (redrawn, n + redrawn)
    assert np.array_equal(got._sum, ref._sum) and got.origin == ref.origin and got.dropped == ref.dropped
    assert all(np.array_equal(smap.drawn_pose(k), ref.pose(k)) for k in range(n))


def test_periodically_read_map_equals_the_read_once_map_when_every_move_is_redrawn():
    """With zero re-draw thresholds every moved keyframe is re-drawn at a read, so the periodically
    read map ends at the final poses, as the map read once does (up to float rounding). With the
    default thresholds a keyframe moved by less stays drawn where it was (the documented price)."""
    cfg = load_mapping_config()
    cfg = cfg.model_copy(update={"grid": cfg.grid.model_copy(update={"pose_threshold": 0.0, "angle_threshold": 0.0})})
    once, poses, _, _ = _feed(80, 0, config=cfg)
    often, _, _, _ = _feed(80, 10, config=cfg)
    xs, ys = np.meshgrid(np.arange(-2, 7, RES) + RES / 2, np.arange(-4, 5, RES) + RES / 2)
    probe = np.column_stack([xs.ravel(), ys.ravel()])
    a, b = once.grid.lookup(probe), often.grid.lookup(probe)
    assert once.draws == 80 and once.redrawn == 0 and often.redrawn > 0
    assert np.abs(a).max() > 1.0
    np.testing.assert_allclose(b, a, atol=1e-9)
    assert all(np.array_equal(often.drawn_pose(k), poses[k]) for k in range(80))
