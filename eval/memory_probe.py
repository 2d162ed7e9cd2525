"""Bytes held by each long-lived structure of a running :class:`~mmwave_slam.backend.pipeline.SlamPipeline`.

:func:`owner_bytes` walks the Python object graph from each named root (``gc.get_referents``), in the
given order, and sums ``sys.getsizeof`` of every object reached (numpy arrays with their data; a view's
base is followed), each object counted once: an object shared by two roots is charged to the first. The
walk does not enter modules, classes, functions, threads or locks, and stops at the objects in ``stop``
(the pipeline and its stages, so a list of records is not charged with the whole pipeline). C++ memory
behind a wrapper (gtsam graph / iSAM2 Bayes tree, kiss-icp's voxel map) is invisible here: it is the RSS
growth minus the growth of every root (:func:`pipeline_owners`, ``long_run --probe``).
"""

from __future__ import annotations

import ctypes
import gc
import sys
import threading
import types

import numpy as np

#: types whose objects belong to no structure (shared program state, not data): never counted
_SKIP = (types.ModuleType, type, types.CodeType, types.FrameType, threading.Thread,
         type(threading.Lock()), type(threading.RLock()))
#: counted but not entered (a closure kept per keyframe is data; its globals and code are not)
_LEAF = (types.FunctionType, types.BuiltinFunctionType, types.MethodType)


def owner_bytes(roots: dict[str, object], stop: list[object] = ()) -> dict[str, int]:
    """Bytes reachable from each root (name -> object), roots walked in order, objects counted once.
    A root that is itself on the ``stop`` list is charged its own size and walked from its referents."""
    stop_ids = {id(o) for o in stop}
    seen = set(stop_ids)
    out: dict[str, int] = {}
    for name, root in roots.items():
        total, stack = 0, [root]
        if id(root) in stop_ids:
            total, stack = sys.getsizeof(root), list(gc.get_referents(root))
        while stack:
            obj = stack.pop()
            if id(obj) in seen or isinstance(obj, _SKIP):
                continue
            seen.add(id(obj))
            try:
                total += sys.getsizeof(obj)
            except TypeError:     # some extension objects do not report a size
                continue
            if isinstance(obj, _LEAF):
                continue
            if isinstance(obj, np.ndarray):
                if obj.base is not None:
                    stack.append(obj.base)
                if obj.dtype != object:
                    continue
            stack.extend(gc.get_referents(obj))
        out[name] = total
    return out


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def malloc_bytes() -> dict[str, int]:
    """glibc's heap (``mallinfo2``): bytes ``in_use`` (allocated chunks + mmapped blocks: numpy data, C++
    objects such as gtsam's, large Python buffers) and ``free_in_heap`` (freed, not returned to the OS:
    fragmentation); empty where glibc >= 2.33 is not the allocator."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = _MallInfo2
        m = libc.mallinfo2()
    except (OSError, AttributeError):
        return {}
    return {"in_use": int(m.uordblks + m.hblkhd), "free_in_heap": int(m.fordblks)}


def pipeline_owners(pipe, smap=None) -> tuple[dict[str, object], list[object]]:
    """The roots of a pipeline's long-lived state (name -> object, in charging order) and the stop list."""
    fe, be = pipe.frontend, pipe.backend
    roots = {
        "updates (KeyframeUpdate, Keyframe, IcpStep, LoopRecord)": pipe.updates,
        "candidates (Candidate, IcpStep)": fe.candidates,
        "frame table": fe.frames,
        "keyframe selector": be.selector,
        "keyframe -> candidate maps": pipe._keyframe_candidate,
        "wheel odometry history": fe.odometry,
        "wheel calibration": fe.calibration,
        "place descriptors": be.loops.places,
        "loop closer (keyframes, records, caches)": be.loops,
        "pose graph (Python side)": be.graph,
        "reduced graph": be.reduced,
        "scan store (index + LRU)": pipe.store,
        "map (grid + per-keyframe)": smap,
        "ICP odometry (Python side)": fe.icp,
        "rest of the frontend": fe,
        "rest of the pipeline": pipe,
    }
    stop = [pipe, fe, be, be.online, be.graph, be.loops, pipe.store, fe.odometry, smap]
    roots = {k: v for k, v in roots.items() if v is not None}
    return roots, [s for s in stop if s is not None]


def probe(pipe, smap=None) -> dict[str, int]:
    """:func:`owner_bytes` of :func:`pipeline_owners` (bytes per structure)."""
    roots, stop = pipeline_owners(pipe, smap)
    return owner_bytes(roots, stop)
