"""Surface-accuracy analysis of DLTPose, in two modes: simulated noise, or the diagnosis of a trained run.

    python -m dltpose.analysis --dataset icbin [--bop-path ROOT] --out DIR [--sigma 2] [--seed 0]
    python -m dltpose.analysis --run RUN --data DATA [--dataset icbin] [--split test] [--max-images N]
        [--error-budget [--sigmas 1 2 5 10 20]] [--json] [--out DIR] [--device auto|cpu|cuda[:N]] [--seed 0]
    python -m dltpose.analysis --run RUN --data DATA --split val --curve [--no-icp] [--max-images N] [--out DIR]

Without ``--run``: the paper's Fig. 5 / Fig. S.1 on simulated noise (:mod:`dltpose.analysis.surface`):
per object, radial noise of ``--sigma`` mm on exact surface points, the DLT's surface-error
curves and the pose error against point noise, written to DIR as PNG plots and analysis.json.

With ``--run``: the diagnosis of a trained run on a split with ground-truth masks
(:mod:`dltpose.analysis.diagnose`): per object, for the run's network, an untrained network of the
same architecture, the per-crop true mean radius and the oracle (the training targets), the radial
MAE (mm) per channel, the DLT surface-error percentiles (mm), RANSAC's success rate, the pre-ICP
rotation (deg) and translation (mm) error, AR with and without ICP (BOP'19, on the processed
images), and the error's structure (rigid-fit residual mm, spread ratio, how often a half-turned
pose fits better). ``--error-budget`` adds the oracle maps with Gaussian radial noise of each
``--sigmas`` (mm) through the pose stage without ICP, beside the network's row. Prints tables,
or with ``--json`` one JSON document; ``--out DIR`` writes DIR/diagnosis.json, the results CSVs
(DIR/results/), their scores (DIR/eval/METHOD/scores.json) and, with the error budget,
DIR/error_budget.png.

With ``--run ... --curve``: the run's learning curve (``dltpose.train --curve-every``) scored
through the pose stage (:mod:`dltpose.analysis.curve`): every snapshot's radial MAE, surface
error p50 and AR without and (unless ``--no-icp``) with ICP, against samples seen and training
minutes, beside the untrained, mean-radius and oracle baselines; ``--out DIR`` writes
DIR/curve.json and DIR/curve.png. Score curves on a validation split, not on the test split.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.cli import add_device_argument, note


def simulate(args) -> int:
    """The simulated-noise mode (Fig. 5 curves and Fig. S.1 sweep per object, see the module docstring)."""
    from dltpose.analysis.surface import (noise_sweep, percentile_table, plot_noise_sweep, plot_surface_error,
                                          surface_errors)
    from dltpose.bop.fileio import write_text_atomic
    from dltpose.bop.models import load_model
    from dltpose.datasets import open_dataset
    from dltpose.eval.errors import symmetry_transforms
    from dltpose.geometry.keypoints import make_keypoints
    from dltpose.geometry.shape import sample_surface
    from dltpose.pose.dlt import solve_dlt

    src = open_dataset(args.dataset, args.bop_path)
    K = src.preset.camera.K
    tables = {}
    for obj_id in src.obj_ids:
        mesh = load_model(src.model_path(obj_id))
        info = src.models_info[obj_id]
        ks = make_keypoints(mesh, "auto", seed=args.seed)
        p = sample_surface(mesh, 20000, seed=args.seed)
        r = np.linalg.norm(p[:, None] - ks.keypoints[None], axis=2)
        r = r + np.random.default_rng(args.seed).normal(size=r.shape) * args.sigma
        curves = {m: surface_errors(solve_dlt(r, ks.keypoints, m), p) for m in ("svd", "refined")}
        tables[obj_id] = {m: percentile_table(e) for m, e in curves.items()}
        plot_surface_error(curves, args.out / f"surface_error_obj_{obj_id:06d}.png",
                           f"obj {obj_id}: DLT surface error at {args.sigma:g} mm radial noise")
        R = np.eye(3)
        t = np.array([0.0, 0.0, 1000.0 * float(np.mean(src.preset.recipe.camera_radius_m))])
        rows = noise_sweep(p[:1000], R, t, K, syms=symmetry_transforms(info), eval_pts=mesh.vertices, seed=args.seed)
        tables[obj_id]["noise_sweep"] = rows
        plot_noise_sweep(rows, args.out / f"noise_sweep_obj_{obj_id:06d}.png", f"obj {obj_id}: pose error vs noise")
        t50 = tables[obj_id]
        print(f"obj {obj_id}: median surface error svd {t50['svd']['p50']:.2f} mm, refined "
              f"{t50['refined']['p50']:.2f} mm; MSSD at sigma 5 mm: "
              f"{next(x['mssd_mm'] for x in rows if x['sigma_mm'] == 5.0):.2f} mm")
    write_text_atomic(args.out / "analysis.json", json.dumps(tables, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m dltpose.analysis", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--dataset", default="icbin", help="dataset name (default icbin)")
    ap.add_argument("--out", type=Path, help="output folder (required without --run)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise, keypoints and surface samples (default 0)")
    sim = ap.add_argument_group("simulated noise (without --run)")
    sim.add_argument("--bop-path", help="BOP root holding the dataset's models (default: built-in or $BOP_PATH)")
    sim.add_argument("--sigma", type=float, default=2.0, help="radial noise (mm) for the Fig. 5 curves (default 2)")
    dg = ap.add_argument_group("diagnosis of a trained run (with --run)")
    dg.add_argument("--run", type=Path, help="run folder of dltpose.train (RUN/models/NAME/model.json)")
    dg.add_argument("--data", type=Path, help="BOP root or the folder given to datagen.render --out")
    dg.add_argument("--split", default="test", help="split folder (default test)")
    dg.add_argument("--max-images", type=int, help="process at most this many images (in the split's order)")
    dg.add_argument("--error-budget", action="store_true",
                    help="add the oracle maps with Gaussian radial noise (--sigmas) through the pose stage without ICP")
    dg.add_argument("--sigmas", type=float, nargs="+", metavar="MM",
                    help="noise sigmas (mm) of the error budget (default 1 2 5 10 20)")
    dg.add_argument("--json", action="store_true", help="print the diagnosis as one JSON document instead of tables")
    dg.add_argument("--curve", action="store_true",
                    help="score every learning-curve snapshot of the run (dltpose.train --curve-every) instead")
    dg.add_argument("--no-icp", action="store_true", help="with --curve: score without ICP only (faster)")
    add_device_argument(dg)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.run is None:
        given = [f for f, v in (("--data", args.data), ("--max-images", args.max_images), ("--sigmas", args.sigmas))
                 if v is not None] + [f for f, v in (("--error-budget", args.error_budget), ("--json", args.json)) if v]
        if given:
            ap.error(f"{', '.join(given)} belong to the diagnosis of a trained run: pass --run RUN (and --data DATA)")
        if args.out is None:
            ap.error("--out DIR is required (or --run RUN --data DATA for the diagnosis of a trained run)")
        return simulate(args)
    if args.data is None:
        ap.error("--run needs --data DATA (the BOP root or datagen.render --out holding DATASET/SPLIT)")
    if args.bop_path is not None:
        ap.error("--bop-path is for the simulated-noise mode; the diagnosis reads --data")
    if args.max_images is not None and args.max_images < 1:
        ap.error("--max-images must be >= 1")
    if args.curve and args.error_budget:
        ap.error("--curve and --error-budget are separate analyses: run them one at a time")
    if args.no_icp and not args.curve:
        ap.error("--no-icp belongs to --curve")
    if args.curve:
        from dltpose.analysis.curve import format_curve, score_curve
        from dltpose.cli import choose_device
        doc = score_curve(args.run, args.data, args.dataset, args.split, max_images=args.max_images,
                          icp=not args.no_icp, device=choose_device(args.device), seed=args.seed, out=args.out)
        print(json.dumps(doc, indent=1) if args.json else format_curve(doc))
        if args.out is not None:
            note(f"wrote {args.out / 'curve.json'} and {args.out / 'curve.png'}")
        return 0
    if args.sigmas is not None and not args.error_budget:
        ap.error("--sigmas needs --error-budget")
    if args.sigmas is not None and any(not (s > 0) for s in args.sigmas):
        ap.error("--sigmas must be > 0 mm")

    from dltpose.analysis.diagnose import SIGMAS_MM, diagnose, format_diagnosis
    from dltpose.cli import choose_device

    sigmas = sorted(set(args.sigmas)) if args.sigmas else SIGMAS_MM
    doc = diagnose(args.run, args.data, args.dataset, args.split, max_images=args.max_images,
                   error_budget=args.error_budget, sigmas_mm=sigmas, out=args.out, device=choose_device(args.device),
                   seed=args.seed)
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(format_diagnosis(doc))
    if args.out is not None:
        plot = f" and {args.out / 'error_budget.png'}" if args.error_budget else ""
        note(f"wrote {args.out / 'diagnosis.json'}{plot}")
    note(f"diagnosis took {doc['seconds']['total']:.1f} s (pose stage {doc['seconds']['pose_stage']:.1f} s, "
         f"evaluation {doc['seconds']['evaluation']:.1f} s)")
    return 0
