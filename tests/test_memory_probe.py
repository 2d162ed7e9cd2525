"""eval/memory_probe.py: bytes per structure, each object charged once to the first root reaching it."""

import sys

import numpy as np

from mmwave_slam.eval.memory_probe import malloc_bytes, owner_bytes


def test_shared_objects_are_charged_to_the_first_root_and_numpy_data_counts():
    big = np.zeros(100_000)                     # 800 kB of data
    a, b = {"x": big, "y": [1.5, 2.5]}, [big, np.ones(10)]
    got = owner_bytes({"a": a, "b": b})
    assert got["a"] >= big.nbytes and got["a"] < big.nbytes + 2000
    assert got["b"] < 1000                      # big already charged to a
    assert owner_bytes({"b": b, "a": a})["b"] >= big.nbytes
    view = big[::2]                             # a view is charged its base
    assert owner_bytes({"v": [view]})["v"] >= big.nbytes


def test_stop_objects_are_not_entered_unless_they_are_the_root():
    class Hub:
        pass

    hub = Hub()
    hub.data = np.zeros(50_000)
    rec = [hub, 1.0]
    assert owner_bytes({"rec": rec}, stop=[hub])["rec"] < 1000
    assert owner_bytes({"hub": hub}, stop=[hub])["hub"] >= hub.data.nbytes
    assert owner_bytes({"f": [len, sys]})["f"] < 1000   # functions counted, not entered; modules skipped


def test_malloc_bytes():
    m = malloc_bytes()
    assert not m or (m["in_use"] > 1e6 and m["free_in_heap"] >= 0)
