"""eval/factor_consistency.py: NEES per factor kind on a synthetic graph with known noise."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from mmwave_slam.backend.g2o import write_g2o
from mmwave_slam.eval import factor_consistency as fc
from mmwave_slam.eval.trajectory import write_tum

N = 1500
#: a correlated covariance (x, y, yaw in gtsam's tangent): the tool must use the full information
COV = np.array([[4e-4, 1.5e-4, 2e-5], [1.5e-4, 1e-4, 1e-5], [2e-5, 1e-5, 1e-4]])


def _write_run(tmp_path, rng: np.random.Generator):
    """A random-walk trajectory, 'good' odometry factors drawn from COV, 'over' factors (i -> i + 2)
    drawn from (2 sigma)^2 = 4 COV, 'diag' factors (i -> i + 3) drawn from COV without its correlations
    and 'short' ones (i -> i + 1) measuring x 10 % short, all stating COV; one key at a time past the truth."""
    steps = np.column_stack([rng.uniform(0.1, 0.3, N - 1), rng.normal(0, 0.02, N - 1), rng.normal(0, 0.1, N - 1)])
    poses = [gtsam.Pose2()]
    for s in steps:
        poses.append(poses[-1].compose(gtsam.Pose2(*s)))
    t = 0.5 * np.arange(N + 1)                       # key N has no truth
    poses.append(poses[-1].compose(gtsam.Pose2(0.2, 0.0, 0.0)))
    chol = np.linalg.cholesky(COV)
    graph, values, rows = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for k, p in enumerate(poses):
        values.insert(k, p)
    pairs = [(i, i + 1, "good", 1.0) for i in range(N)] + [(i, i + 2, "over", 2.0) for i in range(0, N - 2, 2)]
    pairs += [(i, i + 3, "diag", 1.0) for i in range(0, N - 3, 3)] + [(i, i + 1, "short", 1.0) for i in range(N - 1)]
    for i, j, kind, scale in pairs:
        noise = scale * (np.diag(np.sqrt(np.diag(COV))) if kind == "diag" else chol) @ rng.standard_normal(3)
        z = poses[i].between(poses[j]).compose(gtsam.Pose2.Expmap(noise))
        if kind == "short":
            z = gtsam.Pose2(0.9 * z.x(), z.y(), z.theta())
        graph.add(gtsam.BetweenFactorPose2(i, j, z, gtsam.noiseModel.Gaussian.Covariance(COV)))
        rows.append(f"EDGE {i} {j} {kind}")
    write_g2o(graph, values, tmp_path / "graph.g2o")
    lines = [f"VERTEX {k} {tk:.9f}" for k, tk in enumerate(t)]
    (tmp_path / fc.FACTORS_NAME).write_text("\n".join(["# test"] + lines + rows) + "\n")
    xyyaw = np.array([[p.x(), p.y(), p.theta()] for p in poses[:N]])
    write_tum(tmp_path / "ground_truth.tum", t[:N], xyyaw)
    return tmp_path


def test_consistent_and_overconfident_factors_are_told_apart(tmp_path):
    run = _write_run(tmp_path, np.random.default_rng(7))
    stats, uncovered = fc.run_consistency(run)
    by = {s.kind: s for s in stats}
    assert uncovered == 1                            # good N-1 -> N: the key past the truth
    good, over = by["good"], by["over"]
    assert good.count == N - 1 and over.count == (N - 2) // 2
    # chi2(3): mean 3 (sd of the mean of 1500 ~ 0.06), 95 % inside its bound
    assert good.nees_mean == pytest.approx(3.0, abs=0.3)
    assert good.inside_95 == pytest.approx(0.95, abs=0.02)
    assert np.allclose(good.ratio, 1.0, atol=0.07) and np.allclose(good.bias, 0.0, atol=0.08)
    # 2x overconfident: NEES x 4, sigma ratio 2 on every axis
    assert over.nees_mean == pytest.approx(12.0, rel=0.12)
    assert np.allclose(over.ratio, 2.0, rtol=0.08)
    assert over.inside_95 < 0.55                     # chi2(3) at 7.81 / 4: 0.49
    # the full information counts: uncorrelated noise under a correlated claim has
    # E[NEES] = trace(COV^-1 diag(COV)) = 5.59 (a diagonal-only NEES would say 3)
    assert by["diag"].nees_mean == pytest.approx(np.trace(np.linalg.inv(COV) @ np.diag(np.diag(COV))), rel=0.12)
    assert np.allclose(by["diag"].ratio, 1.0, atol=0.1)
    # sign convention: a measurement shorter than the truth has a positive error (truth - measured)
    assert 0.8 < by["short"].bias[0] < 1.2 and abs(by["short"].bias[1]) < 0.2


def test_cli_prints_and_writes_json(tmp_path, capsys):
    run = _write_run(tmp_path, np.random.default_rng(1))
    assert fc.main([str(run), "--json", str(tmp_path / "c.json")]) == 0
    out = capsys.readouterr().out
    assert "good" in out and "over" in out and "1 factors outside the truth" in out
    report = json.loads((tmp_path / "c.json").read_text())[str(run)]
    assert [k["kind"] for k in report["kinds"]] == ["good", "over", "diag", "short"]


def test_bad_inputs_are_named(tmp_path, capsys):
    run = _write_run(tmp_path, np.random.default_rng(2))
    path = run / fc.FACTORS_NAME
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")    # one edge row missing
    with pytest.raises(ValueError, match="do not match"):
        fc.run_consistency(run)
    path.write_text("\n".join(lines + ["EDGE 1 x loop"]) + "\n")
    assert fc.main([str(run)]) == 2
    assert "expected 'VERTEX key t' or 'EDGE i j kind'" in capsys.readouterr().err
    path.write_text("\n".join(line for line in lines if not line.startswith("VERTEX 3 ")) + "\n")
    with pytest.raises(ValueError, match="no time for 1 graph keys"):
        fc.run_consistency(run)
    path.write_text("\n".join(lines) + "\n")
    t, p = fc.read_tum(run / "ground_truth.tum")
    write_tum(run / "ground_truth.tum", t[::5] + 0.25, p[::5])      # sparse, off the key times
    with pytest.raises(ValueError, match="no factor has both keys within"):
        fc.run_consistency(run)
    path.unlink()
    with pytest.raises(ValueError, match="not found"):
        fc.run_consistency(run)


def test_chains_tell_white_from_correlated_errors(tmp_path):
    """Composed over 10 steps, white per-step noise stays consistent; a 10 % scale bias grows ~ N / sqrt(N)."""
    run = _write_run(tmp_path, np.random.default_rng(3))
    key_t, kinds = fc.read_factor_kinds(run / fc.FACTORS_NAME)
    data = fc.load_factors(run / "graph.g2o", kinds, key_t, *fc.read_tum(run / "ground_truth.tum"))
    good = fc.kind_stats(fc.chain_errors(data, "good", 10))[0]
    assert good.kind == "good x10" and good.count == (N - 10) // 5   # windows every 5 keys, inside the truth
    assert good.nees_mean == pytest.approx(3.0, abs=0.5) and np.allclose(good.ratio, 1.0, atol=0.12)
    short1 = fc.kind_stats(fc.chain_errors(data, "short", 1))[0]
    short10 = fc.kind_stats(fc.chain_errors(data, "short", 10))[0]
    assert short10.bias[0] > 2.5 * short1.bias[0] > 2.0      # bias x sqrt(10) = 3.2 in sigma units
    stats, _ = fc.run_consistency(run, spans=(10,))
    assert "good x10" not in [s.kind for s in stats]         # chains only of the run's wheel / ICP kinds
