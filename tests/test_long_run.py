"""eval/long_run.py: a 1-minute repeated-route run through the CLI entry (the 30-minute run is in
docs/performance.md); table structure, consistency of the per-part counts, finite / monotone numbers."""

import json
from dataclasses import dataclass

import numpy as np
import pytest

from mmwave_slam.eval import long_run


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("long")
    assert long_run.main(["--minutes", "1", "--seed", "1", "--window", "20", "--out", str(out)]) == 0
    return json.loads((out / "long_run.json").read_text())


def test_report_header(report):
    assert report["world"] == "thesis_corridor" and report["robot"] == "thesis_3radar"
    assert report["route_at_end"] == "repeat"
    assert report["duration_s"] == pytest.approx(60.0)
    assert report["keyframes"] > 50                    # corridor at ~0.5 m/s, keyframes every ~0.25 m / 0.5 s
    assert report["isam_updates"] >= report["keyframes"]
    assert report["errors"] == 0
    s = report["isam_update_ms"]
    assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"] < 1e3
    assert 0 < report["ate_rmse_final_m"] < 0.3
    assert np.isfinite(report["ate_rmse_online_m"])


@pytest.mark.parametrize("part, rows", [("quarters", 4), ("windows", 3)])
def test_rows_partition_the_run(report, part, rows):
    r = report[part]
    assert len(r) == rows
    assert r[0]["t0_s"] == 0.0 and r[-1]["t1_s"] == pytest.approx(60.0)
    for a, b in zip(r, r[1:]):
        assert a["t1_s"] == pytest.approx(b["t0_s"])
    assert sum(x["keyframes"] for x in r) == report["keyframes"]
    assert sum(x["isam_update_ms"]["n"] for x in r) == report["isam_updates"]
    assert sum(x["loops_accepted"] for x in r) == report["loops"]["accepted"]
    for x in r:
        assert x["keyframes"] > 0
        s = x["isam_update_ms"]
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]
        assert np.isfinite(x["ate_rmse_final_m"]) and x["ate_rmse_final_m"] < 0.5
        assert x["rss_mib"] > 50 and x["peak_rss_mib"] > 50
        assert x["nodes"] > 0 and x["factors"] > x["nodes"] // 2 and x["reduced_graph"] == {}   # full graph: no outcomes
    assert r[-1]["nodes"] == report["nodes"] and r[-1]["factors"] == report["factors"]   # counts when the run ends
    peaks = [x["peak_rss_mib"] for x in r]
    assert peaks == sorted(peaks)                      # a peak never goes down
    assert report["peak_rss_mib"] >= peaks[-1]


def test_memory_composition(report):
    m = report["memory_mib"]
    assert m["counts"]["keyframes"] == report["keyframes"]
    assert m["counts"]["events"] == report["events"]
    # the CLI streams the recording it simulated in a child process: no simulated events held here
    assert report["streamed"] and m["sim_events"] == 0 and report["events"] > 60 * 100
    assert m["map_grid"] > 0.1 and m["place_descriptors"] > 0
    # the scans are on disk, not in RAM (at most the newest keyframe's while it is delivered)
    assert m["scan_store_on_disk"] > 0.5 and m["keyframe_scans"] < 0.05 * m["scan_store_on_disk"]


def test_table_has_a_line_per_row(report):
    lines = long_run.table(report, "quarters")
    assert len(lines) == 5 and "iSAM2" in lines[0] and "facts" in lines[0]


def test_array_bytes_counts_shared_arrays_once():
    @dataclass
    class Box:
        a: np.ndarray
        b: list

    x = np.zeros(100)
    assert long_run.array_bytes([Box(x, [x, np.zeros(10)]), {"k": x}]) == 800 + 80


def test_bad_input():
    with pytest.raises(ValueError, match="minutes"):
        long_run.simulate_long(0, seed=1)
    assert long_run.main(["--minutes", "-1", "--out", "/nonexistent/never"]) == 2
    assert long_run.main(["--minutes", "1", "--window", "0", "--out", "/nonexistent/never"]) == 2
