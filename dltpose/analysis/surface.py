"""Surface-accuracy analysis on simulated noise (the paper's Fig. 5 and Fig. S.1), with PNG plots.

* Fig. 5: sort the pixels of an object by the error between estimated and ground-truth object
  points (mm) and read the error at the 10/25/50/75/100th percentiles; count the points under 10 mm.
* Fig. S.1: add Gaussian noise of growing sigma (mm, per axis) to exact object-frame surface
  points, estimate the pose from them and their exact camera-frame partners by RANSAC-Umeyama, and
  report the MSSD (mm) and MSPD (px) pose errors.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.analysis.pictures import pyplot
from dltpose.bop.fileio import atomic_path
from dltpose.pose import ransac_umeyama
from dltpose.eval.errors import mspd, mssd

PERCENTILES = (10, 25, 50, 75, 100)


def surface_errors(est_pts: np.ndarray, gt_pts: np.ndarray) -> np.ndarray:
    """(P,) Euclidean distance mm between estimated and ground-truth object points (P, 3)."""
    return np.linalg.norm(np.asarray(est_pts, dtype=np.float64) - np.asarray(gt_pts, dtype=np.float64), axis=1)


def percentile_table(errors: np.ndarray, percentiles: Sequence[float] = PERCENTILES, below_mm: float = 10.0) -> dict:
    """{"p10": mm, ..., "p100": mm, "count": P, "below_10mm": n, "fraction_below_10mm": f}."""
    e = np.asarray(errors, dtype=np.float64)
    out = {f"p{int(p)}": float(np.percentile(e, p)) for p in percentiles}
    key = f"{below_mm:g}mm"
    out.update({"count": int(e.size), f"below_{key}": int((e < below_mm).sum()),
                f"fraction_below_{key}": float((e < below_mm).mean()) if e.size else 0.0})
    return out


def _figure():
    return pyplot()


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    return path


def plot_surface_error(curves: dict[str, np.ndarray], path: str | Path, title: str = "Surface error") -> Path:
    """Error (mm) against the percentage of points sorted by error, one curve per entry."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, e in curves.items():
        e = np.sort(np.asarray(e, dtype=np.float64))
        ax.plot(100.0 * np.arange(1, len(e) + 1) / len(e), e, label=name)
    ax.axhline(10.0, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="points sorted by error (%)", ylabel="surface error (mm)", title=title, yscale="log")
    ax.grid(alpha=0.3)
    ax.legend()
    out = _save(fig, path)
    plt.close(fig)
    return out


def noise_sweep(model_pts: np.ndarray, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray,
                sigmas_mm: Sequence[float] = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0), trials: int = 5,
                syms: list[np.ndarray] | None = None, eval_pts: np.ndarray | None = None, seed: int = 0) -> list[dict]:
    """Fig. S.1: mean MSSD (mm) and MSPD (px) of the RANSAC-Umeyama pose from surface points
    ``model_pts`` (N, 3) mm perturbed by N(0, sigma^2) per axis, paired with their exact camera
    points under (R, t_mm). ``eval_pts``: the model points the errors are measured on (default
    ``model_pts``)."""
    rng = np.random.default_rng(seed)
    P = np.asarray(model_pts, dtype=np.float64)
    cam = P @ np.asarray(R).T + np.asarray(t_mm)
    ev = P if eval_pts is None else np.asarray(eval_pts)
    rows = []
    for sigma in sigmas_mm:
        e3, e2 = [], []
        for k in range(trials):
            noisy = P + rng.normal(size=P.shape) * sigma
            res = ransac_umeyama(noisy, cam, inlier_thresh_mm=max(3.0 * sigma * np.sqrt(3), 1.0), seed=seed + k)
            e3.append(mssd(res.R, res.t, R, t_mm, ev, syms))
            e2.append(mspd(res.R, res.t, R, t_mm, K, ev, syms))
        rows.append({"sigma_mm": float(sigma), "mssd_mm": float(np.mean(e3)), "mspd_px": float(np.mean(e2))})
    return rows


def plot_noise_sweep(rows: list[dict], path: str | Path, title: str = "Pose error vs surface-point noise") -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    s = [r["sigma_mm"] for r in rows]
    ax.plot(s, [r["mssd_mm"] for r in rows], "o-", label="MSSD (mm)")
    ax.plot(s, [r["mspd_px"] for r in rows], "s-", label="MSPD (px)")
    ax.set(xlabel="Gaussian noise sigma on surface points (mm)", ylabel="pose error", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    out = _save(fig, path)
    plt.close(fig)
    return out
