"""eval/scale_check: wheel / ICP yaw scales of a run folder against its ground truth."""

import re

import numpy as np
import pytest

from mmwave_slam.backend.candidates import Candidate
from mmwave_slam.eval.frontend_cache import CacheError, save_frontend
from mmwave_slam.eval.scale_check import main, scale_fit, step_table, yaw_report
from mmwave_slam.eval.trajectory import write_tum
from mmwave_slam.frontend.geometry import compose_increments
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.frontend.scan import MergedScan

K_WHEEL = 1.03     # truth = K_WHEEL x wheel yaw
K_ICP = 1.01       # ICP yaw = K_ICP x true yaw (a biased sensor)


def _run_folder(tmp_path, n=300, seed=4):
    """A folder with frontend.npz + ground_truth.tum: 0.5 s steps of 0.2 m, every third one a turn."""
    rng = np.random.default_rng(seed)
    t = 0.5 * np.arange(n + 1)
    true_inc = np.zeros((n, 3))
    true_inc[:, 0] = 0.2
    true_inc[::3, 2] = rng.choice([-1.0, 1.0], size=len(true_inc[::3])) * rng.uniform(0.05, 0.3, len(true_inc[::3]))
    wheel_inc = true_inc.copy()
    wheel_inc[:, 2] = true_inc[:, 2] / K_WHEEL + rng.normal(0.0, 0.001, n)
    truth = compose_increments(true_inc, (1.0, 2.0, 0.5))
    odom = compose_increments(wheel_inc)
    empty = MergedScan(0.0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0))
    cands = [Candidate(0, 0.0, odom[0], empty)]
    for k in range(1, n + 1):
        icp = true_inc[k - 1] * np.array([1.0, 1.0, K_ICP]) + np.array([0.0, 0.0, rng.normal(0.0, 0.005)])
        ok = k % 50 != 0                       # a few failed steps: never used
        if not ok:
            icp = icp + np.array([0.0, 0.0, 0.5])
        cov = np.diag([1e-3, 1e-3, rng.uniform(2e-5, 5e-5)])
        step = IcpStep(t[k - 1], t[k], ok, "" if ok else "poor_fitness", icp, cov, wheel_inc[k - 1], icp, cov, 100, 90, 0.9, 1.0)
        cands.append(Candidate(k, float(t[k]), odom[k], empty, wheel_inc[k - 1], np.eye(3) * 1e-4, step))
    save_frontend(tmp_path / "frontend.npz", cands, [], t, odom, "test", {})
    gt_t = np.arange(0.0, t[-1] - 0.2, 0.02)          # the truth ends before the last candidate
    gt = np.column_stack([np.interp(gt_t, t, truth[:, 0]), np.interp(gt_t, t, truth[:, 1]),
                          np.interp(gt_t, t, np.unwrap(truth[:, 2]))])
    write_tum(tmp_path / "ground_truth.tum", gt_t, gt)
    return tmp_path


def test_scales_recovered(tmp_path, capsys):
    tab = step_table(_run_folder(tmp_path))
    assert tab.uncovered == 1 and len(tab.t) == 299
    rep = yaw_report(tab, times=(50.0, float("inf")))
    assert rep["steps"] == 98                              # 100 turns, 2 failed ICP steps
    assert rep["true_scale"] == pytest.approx(K_WHEEL, abs=0.003)
    assert rep["icp_over_truth"] == pytest.approx(K_ICP, abs=0.003)
    assert rep["icp_error_sd"] == pytest.approx(0.005, abs=0.0015)
    last = rep["by_time"][-1]
    for name in ("weighted", "unweighted"):
        assert last[name] == pytest.approx(K_WHEEL * K_ICP, abs=0.006)
        assert last[f"{name}_error"] == pytest.approx(K_ICP - 1.0, abs=0.005)   # the ICP bias shows as the error
        assert 0.001 < last[f"{name}_sigma"] < 0.01
    first = rep["by_time"][0]
    assert first["steps"] < last["steps"] and first["weighted_sigma"] > last["weighted_sigma"]
    assert main([str(tmp_path)]) == 0
    printed = re.search(r"true wheel yaw scale ([0-9.]+)", capsys.readouterr().out)
    assert float(printed.group(1)) == pytest.approx(rep["true_scale"], abs=1e-4)


def test_scale_fit():
    w = np.array([0.1, -0.2, 0.3, 0.25])
    k, s = scale_fit(w, 1.05 * w)
    assert k == pytest.approx(1.05) and s == pytest.approx(0.0, abs=1e-12)
    k, _ = scale_fit(w, 1.05 * w + np.array([0.0, 0.0, 0.0, 0.1]), var=np.array([1.0, 1.0, 1.0, 1e6]))
    assert k == pytest.approx(1.05, abs=1e-5)              # a heavily down-weighted outlier
    assert np.isnan(scale_fit(w[:1], w[:1])[0])


def test_missing_inputs(tmp_path, capsys):
    with pytest.raises(CacheError, match="frontend.npz"):
        step_table(tmp_path)
    _run_folder(tmp_path, n=10)
    (tmp_path / "ground_truth.tum").write_text("# timestamp tx ty tz qx qy qz qw\n500 0 0 0 0 0 0 1\n501 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="covers none"):
        step_table(tmp_path)
    assert main([str(tmp_path)]) == 2
    assert "covers none" in capsys.readouterr().err
