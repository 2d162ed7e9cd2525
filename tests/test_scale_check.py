"""eval/scale_check: wheel / ICP yaw scales of a run folder against its ground truth."""

import re

import numpy as np
import pytest

from mmwave_slam.backend.candidates import Candidate
from mmwave_slam.eval.frontend_cache import CacheError, save_frontend
from mmwave_slam.eval.scale_check import StepTable, main, scale_fit, step_table, turn_report, turns, yaw_report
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


def _turn_table(seed=2):
    """Eight 90 deg turns of 4 steps (alternating left / right pairs) between straight steps; ICP yaw
    = K_ICP x truth + noise, one failed ICP step in the last turn (a 2-step and a 1-step turn remain),
    two single 0.15 rad steps of opposite sign (below min_turn)."""
    rng = np.random.default_rng(seed)
    yaw = []
    for k in range(8):
        yaw += [0.0, 0.005, 0.0] + [(1 if k % 4 < 2 else -1) * np.pi / 8] * 4
    yaw += [0.0, 0.15, -0.15, 0.0]                  # a left then a right step: two turns
    truth = np.zeros((len(yaw), 3))
    truth[:, 0], truth[:, 2] = 0.1, yaw
    wheel = truth / np.array([1.0, 1.0, K_WHEEL])
    icp = truth * np.array([1.0, 1.0, K_ICP]) + np.column_stack([np.zeros((len(yaw), 2)), rng.normal(0.0, 0.002, len(yaw))])
    ok = np.ones(len(yaw), dtype=bool)
    ok[-6] = False                                   # third step of the last 90 deg turn
    return StepTable(0.5 * np.arange(1, len(yaw) + 1), wheel, truth, icp, np.full(len(yaw), 1e-3), ok)


def test_turn_report():
    tab = _turn_table()
    groups = turns(tab)
    assert [len(g) for g in groups] == [4] * 7 + [2, 1, 1, 1]  # the failed step splits the last turn
    assert all(np.all(np.diff(g) == 1) for g in groups)
    assert turn_report(tab)["count"] == 8                     # min_turn 0.5 rad: + the 2-step half (0.79 rad)
    rep = turn_report(tab, min_turn=0.8)                       # the 7 whole turns
    assert rep["count"] == 7
    assert all(r["steps"] == 4 for r in rep["turns"])
    assert rep["true_scale"] == pytest.approx(K_WHEEL, abs=1e-9)
    assert rep["icp_scale"] == pytest.approx(K_WHEEL * K_ICP, abs=0.003)
    assert rep["icp_scale_error"] == pytest.approx(K_ICP - 1.0, abs=0.003)
    assert rep["error_mean"] == pytest.approx((K_ICP - 1.0) * np.pi / 2, abs=0.003)  # > 0 both ways round
    assert rep["error_sd"] < 0.004 and rep["error_rms"] == pytest.approx(0.0157, abs=0.003)
    # a bias adds up over a turn (4 x 0.0039 rad) while the root sum of squares grows as sqrt(4)
    assert rep["rss_step_error"] == pytest.approx(2 * np.hypot(0.0039, 0.002), abs=0.002)
    assert turn_report(tab, min_turn=2.0)["count"] == 0
    assert np.isnan(turn_report(tab, min_turn=2.0)["icp_scale"])
    assert turns(StepTable(tab.t, tab.wheel, tab.truth, tab.icp, tab.icp_var, np.zeros(len(tab.t), bool))) == []


def test_turns_cli(tmp_path, capsys):
    assert main([str(_run_folder(tmp_path, n=60)), "--turns"]) == 0
    out = capsys.readouterr().out
    assert "turns: ICP turn error rms" in out                 # single-step turns of < 0.5 rad: none counted
    assert re.search(r"\n  0 turns", out)
