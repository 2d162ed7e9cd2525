"""``frontend.npz``: what a run's frontend produced, so ``reoptimize`` can rebuild the graph alone.

Holds every keyframe candidate (time, odometry pose, scan arrays joined with offsets, the odometry
increment + covariance, the wheel translation scale it was calibrated with and the ICP step from the
previous candidate), every merged frame (time,
odometry pose, candidate, frontend latencies in ms), the input scans' times and odometry poses, and
``frontend_hash``: a SHA-256 over everything upstream of the backend graph (frontend, kinematics
and pose-odometry config sections, the seed, the robot, and the log's path, size and mtime).
Poses (x m, y m, yaw rad) in ``odom``; increments and covariances in the earlier candidate's frame.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable

import numpy as np

from mmwave_slam.backend.candidates import Candidate, FrameRecord
from mmwave_slam.backend.frontend_chain import FRONTEND_STAGES
from mmwave_slam.frontend.icp import IcpStep
from mmwave_slam.frontend.scan import MergedScan

CACHE_NAME = "frontend.npz"
SCAN_FIELDS = ("points", "origin", "radar", "doppler", "snr", "moving", "synthetic")
STEP_ARRAYS = ("delta", "covariance", "wheel_delta", "fused", "fused_covariance")
STEP_SCALARS = ("t0", "t1", "ok", "n_points", "n_correspondences", "inlier_ratio", "mahalanobis2")


class CacheError(ValueError):
    """The frontend cache is missing, unreadable or from another format version."""


def frontend_hash(config, robot, log_path: str | Path) -> str:
    """SHA-256 (hex) of everything the frontend output depends on (see the module doc)."""
    path = Path(log_path)
    stat = path.stat() if path.exists() else None
    key = {"frontend": config.frontend.model_dump(mode="json"),
           # history_in_memory only says where old wheel messages are kept (RAM or scratch file), not what they are
           "kinematics": config.backend.kinematics.model_dump(mode="json", exclude={"history_in_memory"}),
           "pose_odometry": config.pipeline.pose_odometry.model_dump(mode="json"),
           "seed": config.pipeline.seed, "robot": robot.model_dump(mode="json"),
           "log": [str(path.resolve()), stat.st_size if stat else None, stat.st_mtime_ns if stat else None]}
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()


def save_frontend(path: str | Path, candidates: list[Candidate], frames: list[FrameRecord],
                  scan_t: np.ndarray, scan_odom: np.ndarray, digest: str, info: dict,
                  scan_of: Callable[[int], MergedScan] | None = None) -> Path:
    """Write the cache (``info``: JSON-able run facts such as counters, stored as text).
    ``scan_of(index)``: a candidate's scan when it is not in memory (``SlamPipeline.candidate_scan``)."""
    n = len(candidates)
    scans = [c.scan if c.scan is not None or scan_of is None else scan_of(c.index) for c in candidates]
    sizes = np.array([len(s) for s in scans], dtype=np.int64)
    out: dict[str, np.ndarray] = {
        "t": np.array([c.t for c in candidates]), "odom": np.array([c.odom for c in candidates]).reshape(n, 3),
        "offsets": np.concatenate([[0], np.cumsum(sizes)]),
        "has_step": np.array([c.wheel_delta is not None for c in candidates], dtype=bool),
        "has_icp": np.array([c.icp is not None for c in candidates], dtype=bool),
        "frame_t": np.array([f.t for f in frames]),
        "frame_odom": np.array([f.odom if f.odom is not None else np.full(3, np.nan) for f in frames]).reshape(-1, 3),
        "frame_candidate": np.array([f.candidate for f in frames], dtype=np.int64),
        "frame_latency": np.array([[f.latency.get(s, 0.0) for s in FRONTEND_STAGES] for f in frames]).reshape(-1, len(FRONTEND_STAGES)),
        "scan_t": np.asarray(scan_t, dtype=np.float64), "scan_odom": np.asarray(scan_odom, dtype=np.float64).reshape(-1, 3),
        "frontend_hash": np.array(digest), "info": np.array(json.dumps(info, default=str)),
    }
    for name in SCAN_FIELDS:
        parts = [getattr(sc, name) for sc in scans]
        out[f"scan_{name}"] = np.concatenate(parts) if parts else np.zeros((0, 3) if name in ("points", "origin") else 0)
    out["wheel_delta"] = np.array([c.wheel_delta if c.wheel_delta is not None else np.zeros(3) for c in candidates]).reshape(n, 3)
    out["wheel_covariance"] = np.array([c.wheel_covariance if c.wheel_covariance is not None else np.zeros((3, 3))
                                        for c in candidates]).reshape(n, 3, 3)
    out["wheel_scale"] = np.array([c.wheel_scale if c.wheel_scale is not None else (np.nan, np.nan)
                                   for c in candidates], dtype=np.float64).reshape(n, 2)
    steps = [c.icp for c in candidates]
    for name in STEP_ARRAYS:
        shape = (3, 3) if "covariance" in name else (3,)
        out[f"icp_{name}"] = np.array([getattr(s, name) if s else np.zeros(shape) for s in steps]).reshape(n, *shape)
    for name in STEP_SCALARS:
        out[f"icp_{name}"] = np.array([float(getattr(s, name)) if s else np.nan for s in steps])
    out["icp_reason"] = np.array([s.reason if s else "" for s in steps], dtype=str)
    path = Path(path)
    np.savez_compressed(path, **out)
    return path


def load_frontend(path: str | Path) -> dict:
    """Read a cache: ``candidates``, ``frames``, ``scan_t``, ``scan_odom``, ``frontend_hash``, ``info``.
    Raises CacheError naming the file when it is missing or incomplete."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
        data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise CacheError(f"{path}: cannot read the frontend cache: {exc}") from None
    try:
        off = data["offsets"]
        # a cache written before wheel_scale existed: not known (no keyframe is re-calibrated afterwards)
        scales = data.get("wheel_scale", np.full((len(data["t"]), 2), np.nan))
        candidates = []
        for k in range(len(data["t"])):
            sl = slice(int(off[k]), int(off[k + 1]))
            scan = MergedScan(float(data["t"][k]), *(data[f"scan_{n}"][sl] for n in SCAN_FIELDS))
            step = None
            if data["has_icp"][k]:
                arrays = {n: data[f"icp_{n}"][k] for n in STEP_ARRAYS}
                sc = {n: data[f"icp_{n}"][k] for n in STEP_SCALARS}
                step = IcpStep(float(sc["t0"]), float(sc["t1"]), bool(sc["ok"]), str(data["icp_reason"][k]),
                               arrays["delta"], arrays["covariance"], arrays["wheel_delta"], arrays["fused"],
                               arrays["fused_covariance"], int(sc["n_points"]), int(sc["n_correspondences"]),
                               float(sc["inlier_ratio"]), float(sc["mahalanobis2"]))
            has = bool(data["has_step"][k])
            ks = scales[k]
            candidates.append(Candidate(k, float(data["t"][k]), data["odom"][k], scan,
                                        data["wheel_delta"][k] if has else None,
                                        data["wheel_covariance"][k] if has else None, step,
                                        None if np.isnan(ks[0]) else (float(ks[0]), float(ks[1]))))
        frames = [FrameRecord(float(t), None if np.isnan(o).any() else o, int(c),
                              dict(zip(FRONTEND_STAGES, map(float, lat))))
                  for t, o, c, lat in zip(data["frame_t"], data["frame_odom"], data["frame_candidate"],
                                          data["frame_latency"])]
        return {"candidates": candidates, "frames": frames, "scan_t": data["scan_t"], "scan_odom": data["scan_odom"],
                "frontend_hash": str(data["frontend_hash"]), "info": json.loads(str(data["info"]))}
    except KeyError as exc:
        raise CacheError(f"{path}: frontend cache lacks {exc}") from None
