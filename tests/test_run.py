"""``run`` on a short simulated bag writes the whole output contract; reoptimize reuses the frontend;
a truncated bag runs up to the damage; CARMEN logs run with the pose odometry."""

from __future__ import annotations

import json
import shutil

import gtsam
import numpy as np
import pytest
import yaml

from mmwave_slam.backend.frontend_chain import FrontendChain
from mmwave_slam.configs.robot import load_robot
from mmwave_slam.eval import factor_consistency as fc
from mmwave_slam.eval import reoptimize as reopt
from mmwave_slam.eval.run import run_log
from mmwave_slam.eval.run_metrics import summary_lines
from mmwave_slam.eval.trajectory import read_tum
from mmwave_slam.configs import ConfigError
from mmwave_slam.io.bags import write_bag
from mmwave_slam.mapping.map_io import load_map
from mmwave_slam.sim.simulator import simulate
from mmwave_slam.sim.world import load_world

DURATION = 30.0
CONTRACT = ("trajectory.tum", "trajectory_scans.tum", "odometry.tum", "ground_truth.tum", "map.pgm", "map.yaml",
            "map.png", "graph.g2o", "graph_factors.txt", "metrics.json", "frontend.npz")


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """30 s of thesis_3radar in the lab room (its route closes a loop in < 30 s), as an MCAP bag."""
    robot, world = load_robot("thesis_3radar"), load_world("lab_room")
    sim = simulate(world, robot, DURATION, seed=1)
    path = tmp_path_factory.mktemp("bag") / "lab.mcap"
    write_bag(path, sim.events, robot, {"world": world.name, "seed": 1, "duration_s": DURATION,
                                        "route": "default", "source": "simulator"})
    return path


@pytest.fixture(scope="module")
def run_dir(bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run_log(bag, out, progress=False)
    return out


def test_run_writes_every_file_of_the_contract(run_dir):
    for name in CONTRACT:
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    t_kf, kf = read_tum(run_dir / "trajectory.tum")
    t_sc, _ = read_tum(run_dir / "trajectory_scans.tum")
    t_gt, _ = read_tum(run_dir / "ground_truth.tum")
    assert len(kf) == m["keyframes"] > 20
    assert len(t_sc) == m["merged_frames"] >= DURATION / 0.1 - 2        # one pose per 0.1 s merged frame
    assert np.all(np.diff(t_kf) > 0) and t_gt[-1] - t_gt[0] == pytest.approx(DURATION, abs=0.1)
    occ = load_map(run_dir / "map.yaml")
    assert occ.resolution == pytest.approx(0.05) and (occ.labels() == 1).sum() > 100
    graph, values = gtsam.readG2o(str(run_dir / "graph.g2o"), False)
    assert values.size() == m["keyframes"] and graph.size() >= m["keyframes"] - 1
    for key in ("duration_s", "wall_s", "real_time_factor", "latency_ms", "peak_rss_mb", "keyframes", "loops",
                "accuracy", "map", "dropped"):
        assert key in m, key
    for stage in ("merge", "doppler", "upsample", "icp", "graph", "loop", "total"):
        assert {"p50_ms", "p95_ms", "p99_ms", "max_ms"} <= set(m["latency_ms"][stage]), stage
    assert m["duration_s"] == pytest.approx(DURATION, abs=0.1) and m["damage"] is None
    assert 0.3 < m["map"]["f1"] <= 1.0
    assert any("ATE rmse" in line for line in summary_lines(m))
    # offline the map is drawn once at the final poses: one drawing per keyframe, no re-draws
    assert m["map_draws"] == m["keyframes"] and m["map_redrawn_keyframes"] == 0
    assert 0 < m["cpu_s"] and m["real_time_factor_cpu"] == pytest.approx(m["duration_s"] / m["cpu_s"])
    assert 0 < m["read_cpu_s"] < m["cpu_s"]   # decoding the bag, timed apart from the pipeline
    amort = m["latency_amortized_ms"]
    assert amort["window_frames"] == 5 and amort["windows"] == m["merged_frames"] // 5
    assert amort["p99_ms"] <= m["latency_ms"]["total"]["max_ms"]
    cal = m["wheel_calibration"]                     # its own key, not inside counts
    assert cal["enabled"] and cal["translation_steps"] > 0 and 0.98 < cal["translation_scale"] < 1.03
    assert not any(k.startswith("calibration_") for k in m["counts"])


def test_factor_kinds_pair_with_graph_g2o(run_dir):
    """graph_factors.txt names the kind of every EDGE_SE2 (same order) and the time of every key; the
    consistency tool reads the run (a 30 s room run: wheel and ICP factors, each NEES finite)."""
    key_t, kinds = fc.read_factor_kinds(run_dir / fc.FACTORS_NAME)
    edges = [line.split()[1:3] for line in (run_dir / "graph.g2o").read_text().splitlines() if line.startswith("EDGE_SE2")]
    assert [[str(i), str(j)] for i, j, _ in kinds] == edges
    t_kf, _ = read_tum(run_dir / "trajectory.tum")
    assert np.array_equal(np.array([key_t[k] for k in sorted(key_t)]), t_kf)
    stats, _ = fc.run_consistency(run_dir, spans=(10,))
    by = {s.kind: s for s in stats}
    assert {"wheel", "icp", "wheel x10"} <= set(by)
    assert len(t_kf) - 3 <= by["wheel"].count <= len(t_kf) - 1     # one per step; the last key may lie past the truth
    assert all(np.isfinite(s.nees_mean) and 0 < s.nees_mean for s in stats)


def test_pipeline_beats_dead_reckoning(run_dir):
    acc = json.loads((run_dir / "metrics.json").read_text())["accuracy"]
    slam, wheels = acc["slam_keyframes"]["ate_rmse_m"], acc["wheel_odometry"]["ate_rmse_m"]
    assert slam < 0.8 * wheels, (slam, wheels)      # measured 0.022 vs 0.052 m (seed 1; 0.032 with fuse_with_wheels off)
    assert slam < 0.05


def test_reoptimize_reuses_the_frontend_and_changes_the_graph(run_dir, tmp_path, monkeypatch):
    def no_frontend(*args, **kwargs):
        raise AssertionError("the frontend ran")

    monkeypatch.setattr(FrontendChain, "process", no_frontend)
    monkeypatch.setattr(reopt, "run_log", no_frontend)
    cfg = yaml.safe_load((reopt.load_slam_config.__globals__["DEFAULT_SLAM_CONFIG"]).read_text())
    cfg["backend"]["loop_closure"].update(min_fitness=0.3, max_rmse=0.3, residual_chi2=1.0e6)
    new = tmp_path / "loose.yaml"
    new.write_text(yaml.safe_dump(cfg))
    m = reopt.reoptimize(run_dir, new, tmp_path / "re", progress=False)
    assert m["reoptimize"]["frontend"] == "reused"
    old = json.loads((run_dir / "metrics.json").read_text())
    assert m["candidates"] == old["candidates"] and m["loops"]["accepted"] > old["loops"]["accepted"]
    assert (tmp_path / "re" / "graph.g2o").read_text() != (run_dir / "graph.g2o").read_text()
    for name in CONTRACT:
        assert (tmp_path / "re" / name).is_file(), name


def test_reoptimize_with_the_same_config_gives_the_same_trajectory(bag, tmp_path, monkeypatch):
    """The wheel scales the candidates were calibrated with round-trip through frontend.npz, so the
    re-built graph re-expresses the same early wheel factors (backend/wheel_recalibration.py). The
    scale is made confident early (1 % instead of 0.3 %) so the 30 s log gets there."""
    cfg = yaml.safe_load((reopt.load_slam_config.__globals__["DEFAULT_SLAM_CONFIG"]).read_text())
    cfg["backend"]["kinematics"]["calibration"]["confident_sigma"] = 0.01
    path = tmp_path / "early.yaml"
    path.write_text(yaml.safe_dump(cfg))
    first = run_log(bag, tmp_path / "run", config=path, progress=False)
    assert first["wheel_recalibration"]["recalibrated_wheel_factors"] > 10
    monkeypatch.setattr(reopt, "run_log", lambda *a, **k: (_ for _ in ()).throw(AssertionError("the frontend ran")))
    m = reopt.reoptimize(tmp_path / "run", path, tmp_path / "re", progress=False)
    assert m["reoptimize"]["frontend"] == "reused"
    assert m["wheel_recalibration"] == first["wheel_recalibration"]
    assert (tmp_path / "re" / "trajectory.tum").read_text() == (tmp_path / "run" / "trajectory.tum").read_text()


def test_reoptimize_reruns_a_changed_frontend(run_dir, tmp_path, monkeypatch):
    cfg = yaml.safe_load((reopt.load_slam_config.__globals__["DEFAULT_SLAM_CONFIG"]).read_text())
    cfg["frontend"]["merge"]["accumulate"]["scans"] = 3
    new = tmp_path / "fe.yaml"
    new.write_text(yaml.safe_dump(cfg))
    calls = []

    def fake_run(log, out, *args, **kwargs):
        out.mkdir(parents=True, exist_ok=True)
        calls.append(log)
        return {"keyframes": 0}

    monkeypatch.setattr(reopt, "run_log", fake_run)
    m = reopt.reoptimize(run_dir, new, tmp_path / "re", progress=False)
    assert calls == [json.loads((run_dir / "metrics.json").read_text())["log"]] and m["reoptimize"]["frontend"] == "re-run" and "frontend" in m["reoptimize"]["reason"]


def test_truncated_bag_runs_up_to_the_damage(bag, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = bag.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    m = run_log(cut, tmp_path / "out", progress=False)
    assert m["damage"] and "cut.mcap" in m["damage"]
    assert 5.0 < m["duration_s"] < 0.8 * DURATION and m["keyframes"] > 5
    assert (tmp_path / "out" / "trajectory.tum").is_file()
    assert any("LOG DAMAGED" in line for line in summary_lines(m))


def test_a_run_that_ends_at_its_first_keyframe_writes_its_outputs(bag, tmp_path):
    """A live run stopped after a moment (one keyframe, no factor between poses) still writes the
    contract: graph.g2o then holds the one vertex."""
    m = run_log(bag, tmp_path / "out", progress=False, max_duration=0.3)
    assert m["keyframes"] == 1
    assert (tmp_path / "out" / "graph.g2o").read_text().startswith("VERTEX_SE2 0 ")
    assert "EDGE_SE2" not in (tmp_path / "out" / "graph.g2o").read_text()
    assert (tmp_path / "out" / "map.pgm").is_file() and (tmp_path / "out" / "trajectory.tum").is_file()


def test_carmen_prefix_runs_with_log_odometry(shared_data, tmp_path):
    log = shared_data / "carmen" / "intel.clf.bz2"
    if not log.is_file():
        pytest.skip(f"{log} is absent")
    m = run_log(log, tmp_path, "carmen_lidar", reference=shared_data / "carmen" / "intel.gfs.log",
                progress=False, max_duration=90.0)
    assert m["metadata"]["prefix_of_log_s"] == 90.0 and m["keyframes"] > 10
    acc = m["accuracy"]["slam_scans"]
    assert acc["matched"] > 5 and acc["ate_rmse_m"] < 0.5
    shutil.rmtree(tmp_path)


def test_outputs_pair_exactly_the_keys_of_the_final_estimate(bag, tmp_path, monkeypatch):
    """A keyframe whose update was lost after its graph update (the full-Intel crash) and an update
    whose key is not in the final estimate: the outputs hold exactly the estimate's keys, and say so."""
    from mmwave_slam.backend.graph_backend import GraphBackend
    from mmwave_slam.backend.pipeline import SlamPipeline

    real_search, real_finish = GraphBackend.search, SlamPipeline.finish

    def lose_key_10(self, item, cand, added):      # the second half of GraphBackend.update
        upd = real_search(self, item, cand, added)
        if upd.key == 10:
            raise RuntimeError("update lost after the graph took keyframe 10")
        return upd

    def drop_key_5(self):
        poses = real_finish(self)
        del poses[5]
        return poses

    monkeypatch.setattr(GraphBackend, "search", lose_key_10)
    monkeypatch.setattr(SlamPipeline, "finish", drop_key_5)
    m = run_log(bag, tmp_path, progress=False, max_duration=15.0)
    t_kf, kf = read_tum(tmp_path / "trajectory.tum")
    fail = m["graph_update_failures"]
    assert fail["keys_without_update"] == {"count": 1, "keys": [10]}
    assert fail["updates_without_pose"] == {"count": 1, "keys": [5]}
    assert fail["keys_without_keyframe"]["count"] == 0 and fail["count"] == 0
    assert len(kf) == m["keyframes"] > 15 and np.all(np.diff(t_kf) > 0)
    assert m["errors"] and "keyframe 10" in m["errors"][0]
    assert m["accuracy"]["slam_keyframes"]["matched"] == len(kf)


def test_paced_replay_follows_the_data_clock(bag, tmp_path):
    """``pace`` replays at that many times real time: 10 s of the log at pace 5 take >= 2 s of wall time
    and give the same trajectory as the fast replay (outputs never depend on timing); pace <= 0 is refused."""
    fast = run_log(bag, tmp_path / "fast", progress=False, max_duration=10.0)
    paced = run_log(bag, tmp_path / "paced", progress=False, max_duration=10.0, pace=5.0)
    assert paced["wall_s"] >= 0.95 * paced["duration_s"] / 5.0 > fast["wall_s"]
    assert paced["metadata"]["replay_pace"] == 5.0
    assert (tmp_path / "paced" / "trajectory.tum").read_bytes() == (tmp_path / "fast" / "trajectory.tum").read_bytes()
    with pytest.raises(ConfigError, match="pace"):
        run_log(bag, tmp_path / "bad", progress=False, pace=0.0)


REDUCED = (("backend.reduced_graph.full_graph_nodes", "20"), ("backend.reduced_graph.merge_distance", "1.0"),
           ("backend.reduced_graph.merge_angle", "1.0"), ("backend.reduced_graph.recent_travel", "0"))


@pytest.mark.parametrize("overrides", [(), REDUCED],
                         ids=["full_graph", "reduced_graph"])
def test_outputs_are_identical_when_every_record_table_spills(bag, run_dir, tmp_path, monkeypatch, overrides):
    """Every SpillRows table (factor rows, update times, keyframe rows, scan index, map rows, ...)
    forced to 3-row chunks, i.e. nearly every record read back from a scratch file: the output files
    are byte-identical to the in-RAM run's (frontend.npz: every array but the timings)."""
    from mmwave_slam.backend.spill_rows import SpillRows

    ref = run_dir
    if overrides:
        ref = tmp_path / "ref"
        run_log(bag, ref, progress=False, overrides=overrides)
    init = SpillRows.__init__
    monkeypatch.setattr(SpillRows, "__init__", lambda self, width, chunk=4096, prefix="mmwave-rows-":
                        init(self, width, 3, prefix))
    out = tmp_path / "spilled"
    m = run_log(bag, out, progress=False, overrides=overrides)
    if overrides:
        assert m["graph"]["reduced_graph"]["attached"] > 10 and m["graph"]["nodes"] < m["keyframes"]
    for name in ("trajectory.tum", "trajectory_scans.tum", "odometry.tum", "icp_odometry.tum", "graph.g2o",
                 "graph_factors.txt", "map.pgm", "map.yaml"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    a, b = np.load(out / "frontend.npz", allow_pickle=True), np.load(ref / "frontend.npz", allow_pickle=True)
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        if k not in ("frame_latency", "info"):
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
