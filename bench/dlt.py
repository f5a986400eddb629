"""DLT throughput and accuracy.

    python -m bench.dlt [--json] [--sizes 10000,100000,1000000]

Throughput: pixels per second of ``solve_dlt`` for each method (svd, linear, refined), backend
(numpy, torch on the CPU, and torch on CUDA when present) and dtype, at each size, with 4 keypoints.
Accuracy: median surface error (mm) at radial noise sigma = 0, 1, 2, 5 mm with 4 keypoints on a
100 mm object (the built-in juice carton scaled to a 100 mm diameter), for surface (fps) and
optimised keypoints.
"""
from __future__ import annotations

import numpy as np
import torch

from bench.report import best_time, emit, parser
from dltpose.datasets.builtin_models import make_juice_carton
from dltpose.pose.dlt import solve_dlt
from dltpose.geometry.keypoints import fps_keypoints, optimized_keypoints
from dltpose.geometry.shape import max_pairwise_distance
from dltpose.geometry.shape import sample_surface


def object_100mm():
    mesh = make_juice_carton()
    mesh.vertices = mesh.vertices * (100.0 / max_pairwise_distance(mesh.vertices))
    return mesh


def throughput(sizes: list[int], keypoints: np.ndarray, rng: np.random.Generator) -> list[dict]:
    rows = []
    backends = ["numpy", "torch-cpu"] + (["torch-cuda"] if torch.cuda.is_available() else [])
    for P in sizes:
        p = rng.uniform(-50, 50, size=(P, 3))
        r64 = np.linalg.norm(p[:, None] - keypoints[None], axis=2) + rng.normal(size=(P, 4))
        for method in ("svd", "linear", "refined"):
            for backend in backends:
                for dtype in ("float64", "float32"):
                    if method == "svd" and dtype == "float32":
                        continue          # the reference runs in float64 only
                    r = r64.astype(dtype)
                    if backend != "numpy":
                        r = torch.from_numpy(r).to("cuda" if backend == "torch-cuda" else "cpu")
                        if backend == "torch-cuda" and method == "svd" and P > 100_000:
                            continue      # batched cuSOLVER SVD of a million tiny matrices is impractically slow

                    def run():
                        out = solve_dlt(r, keypoints, method)
                        if backend == "torch-cuda":
                            torch.cuda.synchronize()
                        return out

                    slow = method == "svd" and P >= 100_000
                    t = best_time(run, repeat=1 if slow else 3, min_time=0.0 if slow else 0.2)
                    rows.append({"method": method, "backend": backend, "dtype": dtype, "pixels": P,
                                 "Mpx_per_s": P / t / 1e6, "ms": t * 1e3})
    return rows


def accuracy(mesh, keypoint_sets: dict[str, np.ndarray], n: int = 20000) -> list[dict]:
    p = sample_surface(mesh, n, seed=3)
    rows = []
    for name, k in keypoint_sets.items():
        clean = np.linalg.norm(p[:, None] - k[None], axis=2)
        for sigma in (0.0, 1.0, 2.0, 5.0):
            r = clean + np.random.default_rng(4).normal(size=clean.shape) * sigma
            row = {"keypoints": name, "sigma_mm": sigma}
            for method in ("svd", "linear", "refined"):
                row[f"{method}_median_mm"] = float(np.median(np.linalg.norm(solve_dlt(r, k, method) - p, axis=1)))
            row["refined_over_svd"] = row["refined_median_mm"] / row["svd_median_mm"] if sigma > 0 else float("nan")
            rows.append(row)
    return rows


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000", help="pixel counts, comma-separated")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    mesh = object_100mm()
    k_fps = fps_keypoints(mesh, 4).keypoints
    k_opt = optimized_keypoints(mesh, 4).keypoints
    speed = throughput(sizes, k_opt, np.random.default_rng(0))
    acc = accuracy(mesh, {"fps": k_fps, "optimized": k_opt})
    torch_threads = torch.get_num_threads()
    if args.json:
        emit("dlt", [], [], True, throughput=speed, accuracy=acc, torch_threads=torch_threads)
        return
    emit("DLT throughput (4 keypoints)", ["method", "backend", "dtype", "pixels", "Mpx_per_s", "ms"], speed, False,
         torch_threads=torch_threads)
    print()
    emit("DLT median surface error, 100 mm object, 4 keypoints",
         ["keypoints", "sigma_mm", "svd_median_mm", "linear_median_mm", "refined_median_mm", "refined_over_svd"],
         acc, False)


if __name__ == "__main__":
    main()
