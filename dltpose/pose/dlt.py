"""Direct Linear Transform: object-frame surface points from radial distances to keypoints.

A pixel's 3D point p (object frame) is at distance r_j from each keypoint k_j. Squaring
||p - k_j||^2 = r_j^2 gives one equation linear in X = [x, y, z, ||p||^2, 1]:

    [-2 k_j^T, 1, ||k_j||^2 - r_j^2] . X = 0            (one row of A per keypoint)

``solve_dlt(radii, keypoints, method)`` solves it for every pixel at once:

* ``"svd"``: the paper's form. The right singular vector of A (N_k x 5) for the smallest singular
  value, divided by its last entry. Batched SVD; the reference, and the slowest.
* ``"linear"``: the same system as least squares M [p; w] = r^2 - ||k||^2 with M = [-2 K, 1]
  (N_k x 4). M depends only on the keypoints, so its pseudo-inverse is computed once and serves
  every pixel: one (P, N_k) x (N_k, 3) product. Equal to ``"svd"`` on noise-free input; with 4
  keypoints both are exactly determined and pass radial noise straight through.
* ``"refined"`` (default): ``"linear"`` followed by Gauss-Newton steps on the sphere residuals
  ||p - k_j|| - r_j, which also enforce w = ||p||^2, the constraint the linear forms ignore, and so
  average the noise of the N_k distances.

Inputs may be numpy arrays or torch tensors (any device); the result has the input's type,
device and floating dtype. Keypoints must not be (nearly) coplanar: M must have full rank.
"""
from __future__ import annotations

from typing import Any

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

METHODS = ("svd", "linear", "refined")
# Smallest / largest singular value of the centred keypoints below which they count as coplanar.
COPLANAR_RATIO = 1e-3
# Pixels are solved in chunks of this many rows so that the temporaries stay in cache.
CHUNK = 1 << 14
# Threads for the Gauss-Newton steps of large numpy inputs.
THREADS = min(8, os.cpu_count() or 1)


class DegenerateKeypointsError(ValueError):
    """The keypoints are (nearly) coplanar, so the DLT system is rank-deficient."""


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def keypoint_conditioning(keypoints: np.ndarray) -> tuple[np.ndarray, float]:
    """Singular values (3,) of the centred keypoints (their spread along the principal axes, in
    the keypoints' unit) and the ratio smallest / largest."""
    k = np.asarray(keypoints, dtype=np.float64)
    s = np.linalg.svd(k - k.mean(0), compute_uv=False)
    if len(s) < 3:
        s = np.concatenate([s, np.zeros(3 - len(s))])
    return s, float(s[-1] / s[0]) if s[0] > 0 else 0.0


def check_keypoints(keypoints: np.ndarray) -> None:
    """Raise :class:`DegenerateKeypointsError` unless there are >= 4 non-coplanar keypoints."""
    k = np.asarray(keypoints, dtype=np.float64)
    if k.ndim != 2 or k.shape[1] != 3 or len(k) < 4:
        raise DegenerateKeypointsError(f"need at least 4 keypoints as an (N_k, 3) array, got shape {k.shape}")
    s, ratio = keypoint_conditioning(k)
    if ratio < COPLANAR_RATIO:
        raise DegenerateKeypointsError(
            f"keypoints are {'coplanar' if ratio == 0 else 'nearly coplanar'}: the spread of the centred keypoints "
            f"along their principal axes is {np.array2string(s, precision=4)} (ratio smallest/largest "
            f"{ratio:.2e} < {COPLANAR_RATIO:g}), so the DLT system has no unique solution; move a keypoint off "
            "the plane of the others")


def linear_operator(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, d) with p = r^2 @ C.T - d for every pixel: C (3, N_k) = first three rows of pinv(M),
    d (3,) = C @ ||k||^2. Float64, computed once per keypoint set."""
    k = np.asarray(keypoints, dtype=np.float64)
    M = np.hstack([-2.0 * k, np.ones((len(k), 1))])
    C = np.linalg.pinv(M)[:3]
    return C, C @ (k ** 2).sum(1)


def _svd_numpy(r: np.ndarray, k: np.ndarray) -> np.ndarray:
    P, n = r.shape
    A = np.empty((P, n, 5), dtype=np.float64)
    A[:, :, :3] = -2.0 * k
    A[:, :, 3] = 1.0
    A[:, :, 4] = (k ** 2).sum(1) - r.astype(np.float64) ** 2
    out = np.empty((P, 3), dtype=np.float64)
    for s in range(0, P, CHUNK):
        vh = np.linalg.svd(A[s:s + CHUNK], full_matrices=True)[2]
        X = vh[:, -1, :]
        out[s:s + CHUNK] = X[:, :3] / X[:, 4:5]
    return out


def _parallel_rows(fn, n_rows: int) -> None:
    """Call ``fn(start, stop)`` over row ranges that cover ``n_rows``, on threads when large:
    rows are independent and numpy's ufuncs and matmul release the GIL."""
    n_threads = min(THREADS, max(1, n_rows // (2 * CHUNK)))
    if n_threads == 1:
        fn(0, n_rows)
        return
    bounds = np.linspace(0, n_rows, n_threads + 1).astype(int)
    with ThreadPoolExecutor(n_threads) as pool:
        list(pool.map(lambda i: fn(bounds[i], bounds[i + 1]), range(n_threads)))


def _linear_numpy(r: np.ndarray, k: np.ndarray) -> np.ndarray:
    """p = r^2 @ C^T - d, chunk by chunk so that r^2 never leaves the cache."""
    C, d = linear_operator(k)
    dt = r.dtype
    Ct, d = np.ascontiguousarray(C.T, dtype=dt), d.astype(dt)
    p = np.empty((len(r), 3), dtype=dt)

    def rows(s0: int, s1: int) -> None:
        buf = np.empty((min(CHUNK, s1 - s0), r.shape[1]), dtype=dt)
        for s in range(s0, s1, CHUNK):
            e = min(s + CHUNK, s1)
            b = buf[:e - s]
            np.multiply(r[s:e], r[s:e], out=b)
            np.matmul(b, Ct, out=p[s:e])
            p[s:e] -= d

    _parallel_rows(rows, len(r))
    return p


def _gauss_newton_numpy(p: np.ndarray, r: np.ndarray, k: np.ndarray, iterations: int) -> np.ndarray:
    """Minimise sum_j (||p - k_j|| - r_j)^2 for every row of p, in place; p (P, 3), r (P, N_k)."""
    _parallel_rows(lambda s, e: _gauss_newton_rows(p[s:e], r[s:e], k, iterations), len(p))
    return p


def _gauss_newton_rows(p: np.ndarray, r: np.ndarray, k: np.ndarray, iterations: int) -> np.ndarray:
    """The Gauss-Newton steps on per-coordinate vectors of one cache-sized chunk at a time, with
    in-place ufuncs: numpy's einsum on (P, N_k, 3) temporaries is ten times slower for these tiny
    inner dimensions. With d = p - k_j, h = 1/||d||^2 and w = 1 - r_j/||d||, the normal equations
    of J_j = d^T / ||d|| are J^T J = sum_j h d d^T and J^T f = sum_j w d."""
    dt = p.dtype
    eps = np.finfo(dt).tiny
    kx, ky, kz = (k[:, i].astype(dt) for i in range(3))
    c = min(CHUNK, len(p))
    buf = np.empty((19, c), dtype=dt)
    for s in range(0, len(p), c):
        e = min(s + c, len(p))
        m = e - s
        b = buf[:, :m]
        x, y, z = b[0], b[1], b[2]
        x[:], y[:], z[:] = p[s:e, 0], p[s:e, 1], p[s:e, 2]
        rc = r[s:e]
        dx, dy, dz, t, h, w, hx, hy = b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10]
        a00, a01, a02, a11, a12, a22, g0, g1 = b[11], b[12], b[13], b[14], b[15], b[16], b[17], b[18]
        for _ in range(iterations):
            a00[:] = a01[:] = a02[:] = a11[:] = a12[:] = a22[:] = g0[:] = g1[:] = 0
            g2 = np.zeros(m, dtype=dt)
            for j in range(len(kx)):
                np.subtract(x, kx[j], out=dx)
                np.subtract(y, ky[j], out=dy)
                np.subtract(z, kz[j], out=dz)
                np.multiply(dx, dx, out=h)
                h += np.multiply(dy, dy, out=t)
                h += np.multiply(dz, dz, out=t)
                np.maximum(h, eps, out=h)
                np.reciprocal(h, out=h)                      # h = 1 / ||d||^2
                np.sqrt(h, out=w)                            # 1 / ||d||
                w *= rc[:, j]
                np.subtract(1.0, w, out=w)                   # w = 1 - r / ||d||
                np.multiply(dx, h, out=hx)
                np.multiply(dy, h, out=hy)
                a00 += np.multiply(hx, dx, out=t)
                a01 += np.multiply(hx, dy, out=t)
                a02 += np.multiply(hx, dz, out=t)
                a11 += np.multiply(hy, dy, out=t)
                a12 += np.multiply(hy, dz, out=t)
                h *= dz
                a22 += np.multiply(h, dz, out=t)
                g0 += np.multiply(w, dx, out=t)
                g1 += np.multiply(w, dy, out=t)
                g2 += np.multiply(w, dz, out=t)
            # Closed-form 3x3 solve by the adjugate; rows with a singular J^T J keep their point.
            sx, sy, sz = _solve3_sym(a00, a01, a02, a11, a12, a22, g0, g1, g2, where=np.where)
            x -= sx
            y -= sy
            z -= sz
        p[s:e, 0], p[s:e, 1], p[s:e, 2] = x, y, z
    return p


def _solve_numpy(r: np.ndarray, k: np.ndarray, method: str, iterations: int) -> np.ndarray:
    dtype = r.dtype if np.issubdtype(r.dtype, np.floating) else np.float64
    if method == "svd":
        return _svd_numpy(r, k).astype(dtype, copy=False)
    r = np.ascontiguousarray(r, dtype=dtype)
    p = _linear_numpy(r, k)
    if method == "refined" and iterations > 0:
        _gauss_newton_numpy(p, r, k.astype(dtype), iterations)
    return p


def _solve_torch(r: Any, k: np.ndarray, method: str, iterations: int) -> Any:
    import torch

    dtype = r.dtype if r.is_floating_point() else torch.float64
    r = r.to(dtype)
    kt = torch.as_tensor(k, dtype=torch.float64, device=r.device)
    if method == "svd":
        A = torch.empty((r.shape[0], r.shape[1], 5), dtype=torch.float64, device=r.device)
        A[:, :, :3] = -2.0 * kt
        A[:, :, 3] = 1.0
        A[:, :, 4] = (kt ** 2).sum(1) - r.to(torch.float64) ** 2
        X = torch.linalg.svd(A, full_matrices=True)[2][:, -1, :]
        return (X[:, :3] / X[:, 4:5]).to(dtype)
    C, d = linear_operator(k)
    Ct = torch.as_tensor(C.T, dtype=dtype, device=r.device)
    dt = torch.as_tensor(d, dtype=dtype, device=r.device)
    p = (r * r) @ Ct - dt
    if method == "refined" and iterations > 0:
        p = _gauss_newton_torch(p, r, kt.to(dtype), iterations)
    return p


def _solve3_sym(a00, a01, a02, a11, a12, a22, g0, g1, g2, where):
    """Solve the symmetric 3x3 systems A x = g elementwise by the adjugate; rows that fail the
    conditioning test get x = 0. ``where(cond, a, b)`` is numpy's or torch's."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    ok = abs(det) > 1e-12 * (abs(a00) + abs(a11) + abs(a22)) ** 3
    inv = where(ok, 1.0 / where(ok, det, det * 0 + 1), det * 0)
    return (inv * (c00 * g0 + c01 * g1 + c02 * g2), inv * (c01 * g0 + c11 * g1 + c12 * g2),
            inv * (c02 * g0 + c12 * g1 + c22 * g2))


def _gauss_newton_torch(p: Any, r: Any, k: Any, iterations: int) -> Any:
    """The same Gauss-Newton steps on torch tensors (any device), out of place, no host copies."""
    import torch

    x, y, z = p[:, 0].clone(), p[:, 1].clone(), p[:, 2].clone()
    tiny = torch.finfo(p.dtype).tiny
    for _ in range(iterations):
        acc = [torch.zeros_like(x) for _ in range(9)]
        for j in range(k.shape[0]):
            dx, dy, dz = x - k[j, 0], y - k[j, 1], z - k[j, 2]
            h = (dx * dx + dy * dy + dz * dz).clamp_min(tiny).reciprocal()
            w = 1.0 - r[:, j] * h.sqrt()
            hx, hy = h * dx, h * dy
            for a, v in zip(acc, (hx * dx, hx * dy, hx * dz, hy * dy, hy * dz, h * dz * dz, w * dx, w * dy, w * dz)):
                a += v
        sx, sy, sz = _solve3_sym(*acc, where=torch.where)
        x, y, z = x - sx, y - sy, z - sz
    return torch.stack([x, y, z], dim=1)


def solve_dlt(radii: Any, keypoints: Any, method: str = "refined", iterations: int = 2) -> Any:
    """Object-frame points from radial distances.

    radii: (P, N_k) distance of each pixel's point to each keypoint; keypoints: (N_k, 3) in the
    object frame, same length unit (mm, or dm as the network predicts). Returns (P, 3) points in
    that unit, of the type (numpy / torch), device and float dtype of ``radii``.
    ``iterations``: Gauss-Newton steps of ``"refined"``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    k = keypoints.detach().cpu().double().numpy() if _is_torch(keypoints) else np.asarray(keypoints, np.float64)
    check_keypoints(k)
    shape = tuple(radii.shape)
    if len(shape) != 2 or shape[1] != len(k):
        raise ValueError(f"radii must be (P, {len(k)}) for {len(k)} keypoints, got {shape}")
    if _is_torch(radii):
        return _solve_torch(radii, k, method, iterations)
    return _solve_numpy(np.asarray(radii), k, method, iterations)
