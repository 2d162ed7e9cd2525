"""eval/compare + compare_report + plots: sweeps, hashing, resume, scoring, report (short simulated log)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmwave_slam.configs import ConfigError
from mmwave_slam.eval import trajectory as tr
from mmwave_slam.eval.compare import (Task, check_overrides, compare, execute, find_reference, make_tasks,
                                      parse_sweep, report_only, slam_config_with)
from mmwave_slam.eval.compare_report import warp_labels
from mmwave_slam.mapping.grid import FREE, OCCUPIED, UNKNOWN

SIM_S = 6.0


@pytest.fixture(scope="module")
def corridor_log(tmp_path_factory) -> str:
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.io.bags import write_bag
    from mmwave_slam.sim.simulator import simulate
    from mmwave_slam.sim.world import load_world

    robot, world = load_robot("thesis_3radar"), load_world("thesis_corridor")
    run = simulate(world, robot, SIM_S, 3)
    path = tmp_path_factory.mktemp("log") / "corridor.mcap"
    write_bag(path, run.events, robot, {"world": world.name, "seed": 3, "duration_s": SIM_S, "source": "simulator"})
    return str(path)


def test_parse_sweep_combinations_and_errors():
    assert parse_sweep(None) == [()]
    pts = parse_sweep(["frontend.icp.kernel=0.3,0.5", "pipeline.seed=1,2"])
    assert len(pts) == 4
    assert (("frontend.icp.kernel", "0.3"), ("pipeline.seed", "2")) in pts
    for bad in ("frontend.icp.kernel", "=1,2", "a.b="):
        with pytest.raises(ConfigError):
            parse_sweep([bad])


def test_overrides_set_and_validated(tmp_path):
    data = slam_config_with([("frontend.icp.kernel", "0.3")])
    assert data["frontend"]["icp"]["kernel"] == 0.3
    check_overrides((("frontend.icp.kernel", "0.3"),), tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="max_correspondence"):     # cross-field rule of the ICP config
        check_overrides((("frontend.icp.kernel", "0.7"),), tmp_path / "c.yaml")
    with pytest.raises(ConfigError, match="unknown key"):
        check_overrides((("frontend.icp.no_such_key", "1"),), tmp_path / "c.yaml")


def test_task_key_depends_on_inputs(corridor_log):
    a = Task(corridor_log, "graph")
    assert a.key() == Task(corridor_log, "graph").key()
    assert a.key() != Task(corridor_log, "graph", overrides=(("frontend.icp.kernel", "0.5"),)).key()
    assert a.key() != Task(corridor_log, "baseline").key()
    assert a.key() != Task(corridor_log, "graph", max_duration=3.0).key()
    with pytest.raises(ConfigError, match="no such log"):
        make_tasks(["/nonexistent.mcap"], None, [()])


def test_gfs_reference_found_beside_intel(shared_data):
    assert find_reference(shared_data / "carmen" / "intel.clf.bz2") == str(shared_data / "carmen" / "intel.gfs.log")
    assert find_reference(shared_data / "carmen" / "fr079.clf.bz2") is None


def test_warp_labels_identity_and_rotation():
    labels = np.full((4, 6), FREE, dtype=np.int8)
    labels[1, 4] = OCCUPIED                       # cell centre (4.5, 1.5) with res 1, origin 0
    same = warp_labels(labels, (0.0, 0.0), 1.0, tr.Alignment(), (4, 6), (0.0, 0.0), 1.0, UNKNOWN)
    np.testing.assert_array_equal(same, labels)
    # rotate +90 deg about the origin: (4.5, 1.5) -> (-1.5, 4.5)
    rot = warp_labels(labels, (0.0, 0.0), 1.0, tr.Alignment(yaw=np.pi / 2), (8, 8), (-4.0, 0.0), 1.0, UNKNOWN)
    i, j = np.nonzero(rot == OCCUPIED)
    assert list(zip(i, j)) == [(4, 2)]            # y 4.5 -> row 4, x -1.5 -> column 2
    assert np.count_nonzero(rot == FREE) == 23    # the other 23 cells of the rotated 4 x 6 map
    assert (rot == UNKNOWN).sum() == 64 - 24


def test_resume_runs_only_the_deleted_task(corridor_log, tmp_path):
    tasks = [Task(corridor_log, "dead_reckoning", max_duration=d) for d in (3.0, SIM_S)]
    ex = execute(tasks, tmp_path, workers=2, progress=False)
    assert sorted(ex.ran) == sorted(t.key() for t in tasks) and not ex.reused
    short = ex.results[tasks[0].key()]
    assert short["duration_s"] == pytest.approx(3.0, abs=0.1)
    assert ex.results[tasks[1].key()]["duration_s"] == pytest.approx(SIM_S, abs=0.1)
    (tmp_path / "tasks" / tasks[1].key() / "result.json").unlink()
    ex2 = execute(tasks, tmp_path, workers=2, progress=False)
    assert ex2.ran == [tasks[1].key()] and ex2.reused == [tasks[0].key()]
    assert ex2.results[tasks[0].key()]["wall_s"] == short["wall_s"]   # read back, not re-run


def test_report_of_dead_reckoning_only(corridor_log, tmp_path):
    scores, _ = compare([corridor_log], tmp_path, methods=["dead_reckoning"], progress=False)
    (row,) = scores[0]["rows"]
    assert 0 < row["accuracy"]["ate_rmse_m"] < 0.5 and row["accuracy"]["matched"] > 40
    d = np.array(row["accuracy"]["distance_m"])
    assert d[0] == 0 and np.all(np.diff(d) >= 0) and 1.0 < d[-1] < 10.0   # 6 s at corridor speed
    assert "| dead_reckoning |" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "corridor_error.png").stat().st_size > 5_000
    # the report again from tasks/ alone: same scores, nothing run
    (tmp_path / "report.md").unlink()
    (again,) = report_only(tmp_path)
    assert again["rows"][0]["accuracy"]["ate_rmse_m"] == row["accuracy"]["ate_rmse_m"]
    assert "| dead_reckoning |" in (tmp_path / "report.md").read_text()
    with pytest.raises(ConfigError, match="no finished runs"):
        report_only(tmp_path / "empty")


@pytest.mark.slow
def test_compare_report_resume_and_failure(corridor_log, tmp_path):
    out = tmp_path / "cmp"
    scores, ex = compare([corridor_log], out, sweep=["frontend.icp.kernel=0.1,0.3"], workers=2, progress=False)
    assert len(ex.ran) == 4 and not ex.reused
    rows = {r["label"]: r for r in scores[0]["rows"]}
    assert set(rows) == {"dead_reckoning", "graph frontend.icp.kernel=0.1", "graph frontend.icp.kernel=0.3", "baseline"}
    for label, r in rows.items():
        assert "error" not in r, r.get("error")
        assert 0 < r["accuracy"]["ate_rmse_m"] < 1.0, label
        assert r["real_time_factor"] > 0 and r["peak_rss_mb"] > 50
    assert scores[0]["world"] == "thesis_corridor"
    assert 0.1 < rows["graph frontend.icp.kernel=0.1"]["map"]["f1"] <= 1.0
    assert "map" in rows["baseline"] and "map" not in rows["dead_reckoning"]
    report = (out / "report.md").read_text()
    assert "| method | ATE RMSE m" in report and "corridor.mcap" in report
    for png in ("corridor_trajectories.png", "corridor_maps.png", "corridor_error.png"):
        assert (out / png).stat().st_size > 10_000
        assert f"({png})" in report
    assert len(json.loads((out / "metrics.json").read_text())[0]["rows"]) == 4
    # resume: delete one finished result -> only that task runs again
    victim = rows["graph frontend.icp.kernel=0.3"]["key"]
    (out / "tasks" / victim / "result.json").unlink()
    scores2, ex2 = compare([corridor_log], out, sweep=["frontend.icp.kernel=0.1,0.3"], workers=2, progress=False)
    assert ex2.ran == [victim] and len(ex2.reused) == 3
    again = {r["label"]: r for r in scores2[0]["rows"]}
    assert again["graph frontend.icp.kernel=0.1"]["accuracy"]["ate_rmse_m"] == \
        rows["graph frontend.icp.kernel=0.1"]["accuracy"]["ate_rmse_m"]


def test_failed_task_is_reported_not_raised(tmp_path):
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"not an mcap file at all")
    ex = execute(make_tasks([str(bad)], None, [()], methods=["dead_reckoning"]), tmp_path / "o", progress=False)
    (result,) = ex.results.values()
    assert "error" in result and "garbage.mcap" in result["error"]
    assert not list((tmp_path / "o" / "tasks").glob("*/result.json"))   # not marked finished: retried next time


def test_cluster_runs_tasks_on_a_local_two_worker_dask_cluster(corridor_log, tmp_path):
    from distributed import LocalCluster  # a declared dependency: its absence is a failure, not a skip

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1) as cluster:
        ex = execute(make_tasks([corridor_log], None, [()], methods=["dead_reckoning"]), tmp_path,
                     cluster=cluster.scheduler_address, progress=False)
    assert len(ex.ran) == 1 and "error" not in next(iter(ex.results.values()))


def test_graph_profile_follows_the_robot(tmp_path):
    """The graph pipeline takes the robot's own SLAM profile (CARMEN laser -> slam_lidar.yaml) with
    the sweep point on top; an explicit config wins; a robot naming a missing profile is a ConfigError."""
    from mmwave_slam.configs import CONFIG_DIR, ConfigError
    from mmwave_slam.configs.robot import load_robot
    from mmwave_slam.eval.slam_config import load_slam_config, profile_path

    assert profile_path(load_robot("carmen_lidar")) == CONFIG_DIR / "slam_lidar.yaml"
    assert profile_path(load_robot("carmen_as_radar")) == CONFIG_DIR / "slam_carmen_radar.yaml"
    assert profile_path(load_robot("thesis_3radar")) == CONFIG_DIR / "slam.yaml"
    lidar = load_slam_config(profile_path(load_robot("carmen_lidar")), [("frontend.icp.kernel", "0.4")])
    assert lidar.frontend.icp.kernel == 0.4 and lidar.overrides == (("frontend.icp.kernel", "0.4"),)
    assert lidar.backend.keyframes.min_distance == load_slam_config(CONFIG_DIR / "slam_lidar.yaml").backend.keyframes.min_distance
    bad = load_robot("thesis_3radar").model_copy(update={"slam_config": "no_such_profile.yaml"})
    with pytest.raises(ConfigError, match="no_such_profile.yaml"):
        profile_path(bad)
