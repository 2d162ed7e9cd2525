"""Small dense linear algebra for compiled kernels (p <= 3 unknowns): the Doppler fit's solver pieces.

Least squares by the normal equations (1 x 1 and 2 x 2 in closed form, 3 x 3 and singular systems by a
cyclic-Jacobi eigen-decomposition: the minimum-norm solution numpy.linalg.lstsq gives), the smallest
singular value of a design matrix from its Gram matrix, and inverses. No LAPACK inside the kernels:
they compile and load several times faster, and a merged frame's systems have tens of rows, where
numpy's per-call overhead, not arithmetic, set the cost. All are ``mmwave_slam.jit.kernel``s (plain
Python with ``MMWAVE_SLAM_NO_JIT=1``); tests/test_doppler.py checks them against numpy.
"""

from __future__ import annotations

import math

import numpy as np

from mmwave_slam.jit import kernel

_SINGULAR = 1e-9       # |det| of a 2 x 2 system or minimal set below this: no unique solution (numerical guard)
_PINV_RCOND = 1e-13    # eigenvalue of a Gram matrix below this share of the largest: zero (rounding level)
_JACOBI_TINY = 1e-18   # off-diagonal below this share of its diagonal geometric mean: zero (Jacobi converged)
_JACOBI_SWEEPS = 30    # bound on the Jacobi sweeps (p <= 3 converges in ~4)


@kernel
def sym_eig(gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (p,) and eigenvectors (columns of a p x p matrix) of a small symmetric matrix by
    cyclic Jacobi rotations (accurate to rounding for p <= 3; no LAPACK in the compiled kernels: they
    compile and load several times faster)."""
    p = gram.shape[0]
    a, v = gram.copy(), np.eye(p)
    for _ in range(_JACOBI_SWEEPS):
        rotated = False
        for i in range(p - 1):
            for j in range(i + 1, p):
                if abs(a[i, j]) <= _JACOBI_TINY * math.sqrt(abs(a[i, i] * a[j, j])):
                    a[i, j] = a[j, i] = 0.0
                    continue
                rotated = True
                theta = (a[j, j] - a[i, i]) / (2.0 * a[i, j])
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0)) if abs(theta) < 1e150 else 0.5 / abs(theta)
                t = t if theta >= 0.0 else -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(p):                  # columns i, j of a and v: a J, v J
                    aki, akj = a[k, i], a[k, j]
                    a[k, i], a[k, j] = c * aki - sn * akj, sn * aki + c * akj
                    vki, vkj = v[k, i], v[k, j]
                    v[k, i], v[k, j] = c * vki - sn * vkj, sn * vki + c * vkj
                for k in range(p):                  # rows i, j: J^T (a J)
                    aik, ajk = a[i, k], a[j, k]
                    a[i, k], a[j, k] = c * aik - sn * ajk, sn * aik + c * ajk
                a[i, j] = a[j, i] = 0.0
        if not rotated:
            break
    w = np.empty(p)
    for i in range(p):
        w[i] = a[i, i]
    return w, v


@kernel
def spread(gram: np.ndarray, rows: int) -> float:
    """Smallest singular value of a design matrix over sqrt(rows): ~ the angular spread (rad), from
    its p x p Gram matrix ``gram`` (the same value as the SVD of the tall matrix, far cheaper; 2 x 2
    in closed form, the planar and non-holonomic models)."""
    if gram.shape[0] == 2 and gram.shape[1] == 2:
        a, b, c = float(gram[0, 0]), float(gram[0, 1]), float(gram[1, 1])
        low = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
    else:
        low = float(np.min(sym_eig(gram)[0]))
    return math.sqrt(max(low, 0.0) / rows)


@kernel
def gram_rows(a: np.ndarray, b: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a^T a`` (p, p) and ``a^T b`` (p,) over the rows where ``rows`` (N, bool) is True."""
    p = a.shape[1]
    gram, rhs = np.zeros((p, p)), np.zeros(p)
    for i in range(a.shape[0]):
        if rows[i]:
            for j in range(p):
                rhs[j] += a[i, j] * b[i]
                for k in range(p):
                    gram[j, k] += a[i, j] * a[i, k]
    return gram, rhs


@kernel
def pinv_apply(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``pinv(gram) @ rhs`` for a symmetric positive semi-definite ``gram``: eigenvalues at the rounding
    level of the largest (``_PINV_RCOND``) count as zero. With ``gram = A^T A``, ``rhs = A^T b`` it is
    the minimum-norm least-squares solution of ``A x = b`` (numpy.linalg.lstsq's)."""
    w, v = sym_eig(gram)
    cut = _PINV_RCOND * np.max(np.abs(w)) if len(w) else 0.0
    out = np.zeros(len(rhs))
    for i in range(len(w)):
        if w[i] > cut:
            proj = 0.0
            for k in range(len(rhs)):
                proj += v[k, i] * rhs[k]
            for k in range(len(rhs)):
                out[k] += v[k, i] * (proj / w[i])
    return out


@kernel
def solve_rows(a: np.ndarray, b: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """:func:`normal_solve` over the rows where ``rows`` is True."""
    gram, rhs = gram_rows(a, b, rows)
    p = len(rhs)
    if p == 1 and gram[0, 0] > 0:
        return rhs / gram[0, 0]
    if p == 2:
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        if abs(det) > _SINGULAR * (gram[0, 0] * gram[1, 1]):
            out = np.empty(2)
            out[0] = (gram[1, 1] * rhs[0] - gram[0, 1] * rhs[1]) / det
            out[1] = (gram[0, 0] * rhs[1] - gram[1, 0] * rhs[0]) / det
            return out
    return pinv_apply(gram, rhs)


def normal_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares ``a @ x = b`` by the normal equations (``a`` full rank: its spread was checked
    or its rows are a consensus set), 1 x 1 and 2 x 2 in closed form, else (3 unknowns, or singular)
    by the eigen-decomposition of ``a^T a``: the minimum-norm solution, lstsq's, when singular."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return solve_rows(a, np.ascontiguousarray(b, dtype=np.float64), np.ones(len(a), dtype=np.bool_))


@kernel
def inverse(gram: np.ndarray) -> np.ndarray:
    """Inverse of a non-singular Gram matrix (its spread was checked), 1 x 1 and 2 x 2 in closed form,
    larger ones from the eigen-decomposition."""
    p = gram.shape[0]
    if p == 1:
        return 1.0 / gram
    if p == 2:
        det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
        out = np.empty((2, 2))
        out[0, 0], out[0, 1] = gram[1, 1] / det, -gram[0, 1] / det
        out[1, 0], out[1, 1] = -gram[1, 0] / det, gram[0, 0] / det
        return out
    w, v = sym_eig(gram)
    out = np.zeros((p, p))
    for i in range(p):
        for j in range(p):
            for k in range(p):
                out[i, j] += v[i, k] * (v[j, k] / w[k])
    return out


@kernel
def residuals(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``b - a @ x`` (N,)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        s = 0.0
        for j in range(a.shape[1]):
            s += a[i, j] * x[j]
        out[i] = b[i] - s
    return out
