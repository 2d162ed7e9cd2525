"""A log streamed through SlamPipeline + SlamMap with the map read every N keyframes, as a live reader does.

``python -m mmwave_slam.eval.map_reads LOG N OUT.npz [--trace] [key=value ...]`` reads ``SlamMap.grid``
after every N-th keyframe (N = 0: once at the end, as ``mmwave-slam run``), prints a JSON line (keyframes,
draws, re-draws, process CPU s of the run and of the reads) and saves the final grid (``sum``: unclamped
log-odds, ``origin`` m, ``labels``) to OUT.npz, so two trees or two read periods can be compared as arrays.
``--trace``: every 1000 keyframes, the bytes tracemalloc finds allocated in mapping/grid.py and
mapping/slam_map.py minus the grid array (its area, not its keyframes): the map's RAM per keyframe
(docs/performance.md "Occupancy grid: no per-keyframe record in RAM"). ``key=value``: config overrides.
"""

from __future__ import annotations

import json
import sys
import time
import tracemalloc

import numpy as np

from mmwave_slam.backend.pipeline import SlamPipeline
from mmwave_slam.eval.slam_config import load_slam_config, profile_path
from mmwave_slam.io.logs import open_log
from mmwave_slam.mapping.slam_map import SlamMap

PROBE_EVERY = 1000      # keyframes between two tracemalloc probes


def map_bytes(smap: SlamMap) -> int:
    """Bytes traced in the mapping modules, without the grid array (tracemalloc must be tracing)."""
    snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(True, "*mapping/grid.py"),
                                                       tracemalloc.Filter(True, "*mapping/slam_map.py")])
    return sum(s.size for s in snap.statistics("filename")) - smap._grid._sum.nbytes


def map_read_run(log_path: str, every: int, trace: bool = False, overrides: tuple = ()) -> tuple[dict, SlamMap]:
    """Run the log; the map read after every ``every``-th keyframe (0: at the end only). Returns the
    summary dict and the map (read at the end)."""
    if every < 0:
        raise ValueError(f"read period must be >= 0 keyframes, got {every}")
    log = open_log(log_path, None, None, recover=True)
    cfg = load_slam_config(profile_path(log.robot), overrides)
    pipe = SlamPipeline(log.robot, cfg, np.random.default_rng(cfg.pipeline.seed))
    smap = SlamMap(cfg.mapping).attach(pipe)
    n, read_s, probes = [0], [0.0], []

    def read() -> None:
        c = time.process_time()
        _ = smap.grid
        read_s[0] += time.process_time() - c

    def on_keyframe(_update) -> None:
        n[0] += 1
        if every and n[0] % every == 0:
            read()
        if trace and n[0] % PROBE_EVERY == 0:
            probes.append((n[0], map_bytes(smap)))

    pipe.on_keyframe.append(on_keyframe)
    if trace:
        tracemalloc.start(1)
    cpu = time.process_time()
    for event in log.events():
        pipe.process(event)
    pipe.finish()
    read()
    out = dict(keyframes=n[0], draws=smap.draws, redrawn=smap.redrawn, cpu_s=time.process_time() - cpu,
               map_read_cpu_s=read_s[0], grid_array_bytes=smap.grid._sum.nbytes)
    if trace:
        out.update(map_bytes=probes + [(n[0], map_bytes(smap))])
        tracemalloc.stop()
    return out, smap


def main(argv: list[str]) -> None:
    if len(argv) < 3:
        raise SystemExit(__doc__)
    overrides = tuple(tuple(a.split("=", 1)) for a in argv[3:] if "=" in a)
    out, smap = map_read_run(argv[0], int(argv[1]), "--trace" in argv, overrides)
    print(json.dumps(out))
    g = smap.grid
    np.savez(argv[2], sum=g._sum, origin=np.array(g.origin), labels=g.labels(smap.config.export))


if __name__ == "__main__":
    main(sys.argv[1:])
