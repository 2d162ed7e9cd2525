"""Particle-filter baseline end to end: Intel prefix through the CLI, outputs, determinism, sim corridor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmwave_slam.baseline.config import load_baseline_config
from mmwave_slam.baseline.run import run_baseline
from mmwave_slam.cli import main
from mmwave_slam.eval.trajectory import read_tum
from mmwave_slam.io.logs import open_log
from mmwave_slam.mapping.map_io import load_map


@pytest.fixture(scope="module")
def intel(shared_data):
    return open_log(shared_data / "carmen/intel.clf.bz2")


def test_intel_prefix_cli_writes_the_output_contract(shared_data, tmp_path):
    out = tmp_path / "run"
    code = main(["baseline", str(shared_data / "carmen/intel.clf.bz2"), "--out", str(out), "--particles", "10",
                 "--max-scans", "250", "--no-progress", "--ground-truth", str(shared_data / "carmen/intel.gfs.log")])
    assert code == 0
    for name in ("trajectory.tum", "odometry.tum", "ground_truth.tum", "map.pgm", "map.yaml", "map.png", "metrics.json"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 250 and m["particles"] == 10
    assert 60 <= m["updates"] <= 100 and m["resamplings"] >= 1
    assert m["peak_rss_mb"] > 0 and m["update_latency_ms"]["p50"] > 0
    assert m["ate_matched"] >= 3 and m["ate_rmse_m"] < 0.3      # gfs poses, SE(2)-aligned on the first
    t, poses = read_tum(out / "trajectory.tum")
    assert len(t) == m["updates"] and np.all(np.diff(t) > 0)
    occ = load_map(out / "map.yaml")
    assert (occ.labels() == 1).sum() > 300 and occ.resolution == pytest.approx(0.05)


def test_same_seed_same_run_other_seed_other_run(intel, tmp_path):
    cfg = load_baseline_config()
    a = run_baseline(intel, cfg, tmp_path / "a", particles=5, max_scans=150, progress=False)
    b = run_baseline(intel, cfg, tmp_path / "b", particles=5, max_scans=150, progress=False)
    c = run_baseline(intel, cfg.model_copy(update={"seed": 1}), tmp_path / "c", particles=5, max_scans=150,
                     progress=False)
    ta, pa = read_tum(tmp_path / "a/trajectory.tum")
    tb, pb = read_tum(tmp_path / "b/trajectory.tum")
    _, pc = read_tum(tmp_path / "c/trajectory.tum")
    assert np.array_equal(pa, pb) and np.array_equal(ta, tb)
    assert (tmp_path / "a/map.pgm").read_bytes() == (tmp_path / "b/map.pgm").read_bytes()
    assert not np.allclose(pa, pc)
    assert a["updates"] == b["updates"] == c["updates"]


def test_log_without_scans_is_a_clear_error(tmp_path):
    from pathlib import Path

    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.io.events import WheelSpeeds
    from mmwave_slam.io.logs import Log, LogError

    log = Log(path=Path("x"), format="sim", robot=load_robot("thesis_3radar"),
              in_memory=[WheelSpeeds(0.1 * k, 1.0, 1.0) for k in range(10)])
    with pytest.raises(LogError, match="no laser scans or radar frames"):
        run_baseline(log, load_baseline_config(), tmp_path, particles=2, progress=False)


@pytest.fixture(scope="module")
def lab_lidar_log():
    """A 30 s simulated lab_room run with a planar lidar of 8 m range (a Hokuyo UTM class; the
    TurtleBot3 LDS-01's 3.5 m leaves the 10 m room's long axis unobservable along the south wall)."""
    from pathlib import Path

    from mmwave_slam.configs.robot import Laser, Pose3, load_robot
    from mmwave_slam.io.logs import Log
    from mmwave_slam.sim.config import load_sim_config
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    sim_cfg = load_sim_config()
    sim_cfg = sim_cfg.model_copy(update={"lidar": sim_cfg.lidar.model_copy(update={"range_max": 8.0})})
    robot = load_robot("turtlebot3_1radar")
    sim = simulate(load_world("lab_room"), robot, 30.0, seed=1, config=sim_cfg, lidar=True, progress=False)
    laser = Laser(name=sim_cfg.lidar.name, mount=Pose3(z=sim_cfg.lidar.mount.z), range_window=(0.12, 8.0), fov=6.2832)
    return Log(path=Path("lab_lidar"), format="sim", robot=robot.model_copy(update={"lasers": [laser]}),
               in_memory=list(sim.events))


def test_tuned_lidar_profile_beats_dead_reckoning_on_a_short_lab_run(lab_lidar_log, tmp_path):
    from mmwave_slam.baseline.config import profile_path

    cfg = load_baseline_config(profile_path("tuned", laser=True), overrides=["gmapping.lskip=3"])
    m = run_baseline(lab_lidar_log, cfg, tmp_path, particles=8, progress=False)
    assert m["ate_matched"] > 50 and m["matches_accepted"] > 0.8 * 8 * (m["updates"] - 1)
    # measured: tuned 0.046 m, dead reckoning 0.162 m; the matcher off (thesis profile) 0.107 m, the old
    # log-odds maps were worse than dead reckoning: both would fail here
    assert m["ate_rmse_m"] < 0.45 * m["odometry_ate_rmse_m"]
    assert m["ate_rmse_m"] < 0.09
