"""The graph pipeline on a real laser log: `run` on an Intel prefix with the lidar profile
(configs/slam_lidar.yaml) against the gfs corrected poses, and the profile itself."""

from __future__ import annotations

import json

import pytest

from mmwave_slam.cli import main
from mmwave_slam.configs import CONFIG_DIR
from mmwave_slam.eval.slam_config import load_slam_config

LIDAR_PROFILE = CONFIG_DIR / "slam_lidar.yaml"


def test_lidar_profile_validates():
    cfg = load_slam_config(LIDAR_PROFILE)
    assert cfg.path == LIDAR_PROFILE
    radar = load_slam_config()
    # what makes it a lidar profile (docs/carmen.md "SLAM on the real logs")
    assert cfg.frontend.merge.accumulate.scans == 1 and radar.frontend.merge.accumulate.scans > 1
    assert cfg.frontend.icp.max_range >= 20.0 > radar.frontend.icp.max_range
    assert cfg.backend.keyframes.max_interval is None
    # reversed revisits of a 180 deg laser need spatial loop submaps of the candidate's own pass (docs/carmen.md
    # "Loops on reversed revisits"); the radar profiles keep the sequential ones
    lc = cfg.backend.loop_closure
    assert lc.submap == "space" and lc.submap_span is not None and radar.backend.loop_closure.submap == "sequence"
    # everything else is the radar file's (only LIDAR-marked keys differ)
    assert cfg.mapping == radar.mapping and cfg.backend.graph == radar.backend.graph


def test_intel_prefix_run_beats_odometry(shared_data, tmp_path):
    """100 s of Intel (509 scans): measured 0.074 m ATE (scans vs gfs; log odometry 0.285 m, the
    radar-tuned slam.yaml ~0.5 m at 200 s). ~10 s CPU."""
    carmen = shared_data / "carmen"
    out = tmp_path / "intel100"
    code = main(["run", str(carmen / "intel.clf.bz2"), "--robot", "carmen_lidar", "--config", str(LIDAR_PROFILE),
                 "--reference", str(carmen / "intel.gfs.log"), "--max-duration", "100", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["metadata"]["odometry_source"] == "laser robot pose"
    assert m["metadata"]["prefix_of_log_s"] == 100.0 and m["duration_s"] == pytest.approx(100.0, abs=0.5)
    acc = m["accuracy"]
    assert acc["slam_scans"]["matched"] >= 35                           # gfs has ~1 pose per 3 s
    assert acc["slam_scans"]["ate_rmse_m"] < 0.15
    assert acc["slam_scans"]["ate_rmse_m"] < 0.5 * acc["wheel_odometry"]["ate_rmse_m"]
    assert acc["slam_scans"]["ate_rot_rmse_deg"] < 4.0                 # measured 2.8 deg
    assert m["icp"].get("accepted", 0) >= 0.95 * m["candidates"]         # dense laser: ICP nearly always ok
    assert 30 <= m["keyframes"] <= 150                                  # 0.5 m / 0.3 rad keyframes, no timer


CARMEN_RADAR_PROFILE = CONFIG_DIR / "slam_carmen_radar.yaml"
# The keys configs/slam_carmen_radar.yaml changes from slam.yaml, each marked "CARMEN:" in the file.
CARMEN_RADAR_KEYS = {"backend.keyframes.max_interval", "backend.reduced_graph.enabled", "pipeline.pose_odometry.translation_variance",
                     "pipeline.pose_odometry.rotation_variance", "pipeline.pose_odometry.rotation_per_metre",
                     "pipeline.pose_odometry.translation_per_radian"}


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        out.update(_flat(value, name + ".") if isinstance(value, dict) else {name: value})
    return out


def test_carmen_radar_profile_changes_only_marked_keys():
    import yaml

    cfg = load_slam_config(CARMEN_RADAR_PROFILE)
    assert cfg.backend.keyframes.max_interval is None
    radar = _flat(yaml.safe_load((CONFIG_DIR / "slam.yaml").read_text()))
    text = CARMEN_RADAR_PROFILE.read_text()
    carmen = _flat(yaml.safe_load(text))
    assert carmen.keys() == radar.keys()
    assert {k for k in radar if radar[k] != carmen[k]} == CARMEN_RADAR_KEYS
    marked = [line.split(":")[0].strip() for line in text.splitlines() if "# CARMEN:" in line]
    assert sorted(marked) == sorted(k.rsplit(".", 1)[1] for k in CARMEN_RADAR_KEYS)


def test_intel_prefix_as_radar_beats_odometry(shared_data, tmp_path):
    """100 s of Intel degraded to three radars (carmen_as_radar) with slam_carmen_radar.yaml: measured
    0.162 m ATE (scans vs gfs) vs 0.280 m log odometry, 67 keyframes of 200 candidates, ICP 195 of 199.
    ~10 s CPU. (600 s and the full log stay far off, docs/carmen.md "SLAM on the real logs".)"""
    carmen = shared_data / "carmen"
    out = tmp_path / "intel100_radar"
    code = main(["run", str(carmen / "intel.clf.bz2"), "--robot", "carmen_as_radar", "--config",
                 str(CARMEN_RADAR_PROFILE), "--reference", str(carmen / "intel.gfs.log"), "--max-duration", "100",
                 "--out", str(out), "--no-progress"])
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["robot"] == "carmen_as_radar" and m["dropped"] == {}
    acc = m["accuracy"]
    assert acc["slam_scans"]["matched"] >= 35
    assert acc["slam_scans"]["ate_rmse_m"] < 0.25
    assert acc["slam_scans"]["ate_rmse_m"] < 0.75 * acc["wheel_odometry"]["ate_rmse_m"]
    assert m["icp"].get("accepted", 0) >= 0.9 * m["candidates"]
    assert 40 <= m["keyframes"] <= 120                                  # 0.2 m / 0.2 rad keyframes, no timer
