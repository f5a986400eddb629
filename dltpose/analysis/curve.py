"""Learning curves: a run's snapshots (``dltpose.train --curve-every``) scored through the pose
stage, and pictures of one run or several side by side.

    python -m dltpose.analysis --run RUN --data DATA --split val --curve [--max-images N] [--no-icp] --out DIR
    python -m dltpose.analysis.curve RUN [RUN ...] --out FILE.png [--labels A,B]   # validation crops only

The first scores every point of ``RUN/models/NAME/curve.json`` (:mod:`dltpose.train.curve`) on a
split with ground-truth masks, through :func:`dltpose.analysis.diagnose.diagnose`, beside its
baselines on the same instances (the untrained network, each crop's true mean radius, the oracle
targets): radial MAE, median surface error, AR without ICP and (unless ``--no-icp``) with ICP,
per object, against samples seen and training minutes. It writes DIR/curve.json and
DIR/curve.png. The second draws the training-time validation figures (radial MAE, surface
error p50 on the validation crops) of several runs on common axes, against samples and minutes,
with the mean-radius baseline: the picture that ranks learning changes.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dltpose import runs
from dltpose.analysis.pictures import png_bytes, pyplot
from dltpose.bop.fileio import save_json
from dltpose.cli import note, run_cli
from dltpose.errors import DltposeError
from dltpose.learn.checkpoint import load_checkpoint
from dltpose.learn.network import build_network
from dltpose.train.curve import load_curve

BASELINES = ("untrained", "mean-radius", "oracle")
FIGURES = (("radial_mae_mm", "radial MAE (mm)"), ("surface_mm_p50", "surface error p50 (mm)"),
           ("AR_noicp", "AR without ICP"), ("AR", "AR with ICP"))


def point_label(samples: int) -> str:
    """The predictor name of the snapshot after ``samples`` samples."""
    return f"samples-{int(samples)}"


def model_curves(run: Path) -> dict[str, dict]:
    """``{model name: curve document}`` of every ``RUN/models/NAME`` that has a learning curve."""
    out = {f.name: load_curve(f) for f in runs.trained_model_dirs(run) if runs.curve_path(f).is_file()}
    if not out:
        raise DltposeError(f"{runs.models_dir(run)}: no model has a learning curve (RUN/models/NAME/curve.json); "
                           f"train with python -m dltpose.train --curve-every SAMPLES")
    return out


def snapshot_models(run: Path, samples: int, trained: dict, device: torch.device) -> dict:
    """``{obj_id: PoseModel}``: the run's models (as ``trained``, from
    :func:`dltpose.infer.models.load_pose_models`) with each network's weights after ``samples``."""
    from dataclasses import replace
    out, done = {}, {}
    for o, pm in trained.items():
        if pm.name not in done:
            ck = load_checkpoint(runs.snapshot_path(runs.model_dir(run, pm.name), samples), map_location=device)
            net = build_network(ck["network"]).to(device)
            net.load_state_dict(ck["model"])
            net.eval()
            done[pm.name] = replace(pm, net=net)
        out[o] = done[pm.name]
    return out


def _pose_figures(block: dict) -> dict:
    se = block.get("surface_error_mm") or {}
    return {"radial_mae_mm": block.get("radial_mae_mm_mean"), "surface_mm_p50": se.get("p50"),
            "AR": block.get("AR"), "AR_noicp": block.get("AR_noicp"), "instances": block.get("instances")}


def score_curve(run: Path, data: Path, dataset: str, split: str, *, max_images: int | None = None,
                icp: bool = True, device: str | torch.device = "cpu", seed: int = 0,
                out: Path | None = None) -> dict:
    """The curve document of ``run`` scored on ``data/dataset/split`` (module docstring): one
    point per sample count that every model of the run has a snapshot of."""
    from dltpose.analysis.diagnose import diagnose
    from dltpose.infer.models import load_pose_models
    run, data = Path(run), Path(data)
    device = torch.device(device) if not isinstance(device, torch.device) else device
    curves = model_curves(run)
    counts = sorted(set.intersection(*({p["samples"] for p in c["points"]} for c in curves.values())))
    if not counts:
        raise DltposeError(f"{run}: its models' learning curves share no sample count")
    trained = load_pose_models(run, device)
    snaps = [(point_label(n), snapshot_models(run, n, trained, device)) for n in counts]
    note(f"scoring {len(counts)} learning-curve points of {run} on {dataset}/{split}")
    doc = diagnose(run, data, dataset, split, max_images=max_images, device=device, seed=seed, snapshots=snaps,
                   icp=icp, out=None)
    first = next(iter(curves.values()))
    by_samples = {p["samples"]: p for p in first["points"]}
    points = []
    for n in counts:
        p = by_samples[n]
        points.append({"samples": n, "step": p["step"], "train_seconds": p["train_seconds"],
                       "minutes": p["train_seconds"] / 60.0, "lr": p["lr"], "train_loss": p["train_loss"],
                       "validation": {name: c_pt["validation"] for name, c in curves.items()
                                      for c_pt in c["points"] if c_pt["samples"] == n},
                       "objects": {o: _pose_figures(b["predictors"][point_label(n)])
                                   for o, b in doc["objects"].items()},
                       "overall": doc["overall"][point_label(n)]})
    result = {"run": str(run), "data": str(data), "dataset": dataset, "split": split, "images": doc["images"],
              "icp": bool(icp), "models": {k: {"every_samples": c["every_samples"], "batch_size": c["batch_size"],
                                               "config": c.get("config")} for k, c in curves.items()},
              "baselines": {name: {"objects": {o: _pose_figures(b["predictors"][name])
                                               for o, b in doc["objects"].items()},
                                   "overall": doc["overall"][name]} for name in BASELINES},
              "validation_baselines": {k: c["baselines"] for k, c in curves.items()},
              "points": points, "seconds": doc["seconds"]}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        save_json(out / "curve.json", result)
        runs.curve_plot_path(out).write_bytes(plot_scored_curve(result))
    return result


def format_curve(doc: dict) -> str:
    """One table per object: the figures of every point, then the baselines."""
    lines = [f"learning curve of {doc['run']} on {doc['dataset']}/{doc['split']}: {doc['images']} images, "
             f"ground-truth masks; lengths mm" + ("" if doc["icp"] else "; without ICP only")]

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    for o in doc["points"][0]["objects"]:
        lines += ["", f"obj {o}", f"{'row':<14} {'samples':>8} {'minutes':>7} {'radial MAE':>10} {'surf p50':>8} "
                                   f"{'AR no ICP':>9} {'AR ICP':>6}"]
        for p in doc["points"]:
            r = p["objects"][o]
            lines.append(f"{'network':<14} {p['samples']:>8} {p['minutes']:>7.1f} {f(r['radial_mae_mm'], '.1f'):>10} "
                         f"{f(r['surface_mm_p50'], '.1f'):>8} {f(r['AR_noicp'], '.3f'):>9} {f(r['AR'], '.3f'):>6}")
        for name in BASELINES:
            r = doc["baselines"][name]["objects"][o]
            lines.append(f"{name:<14} {'':>8} {'':>7} {f(r['radial_mae_mm'], '.1f'):>10} "
                         f"{f(r['surface_mm_p50'], '.1f'):>8} {f(r['AR_noicp'], '.3f'):>9} {f(r['AR'], '.3f'):>6}")
    last = doc["points"][-1]["overall"]
    lines += ["", f"all objects at {doc['points'][-1]['samples']} samples: AR {f(last['AR'], '.3f')} / "
                  f"{last['AR_noicp']:.3f} without ICP; untrained {f(doc['baselines']['untrained']['overall']['AR'], '.3f')}"
                  f" / {doc['baselines']['untrained']['overall']['AR_noicp']:.3f}; mean radius "
                  f"{f(doc['baselines']['mean-radius']['overall']['AR'], '.3f')} / "
                  f"{doc['baselines']['mean-radius']['overall']['AR_noicp']:.3f}"]
    return "\n".join(lines)


# --- pictures -------------------------------------------------------------------------------------

def _minutes_axis(ax, samples: Sequence[float], minutes: Sequence[float]) -> None:
    """A top axis in training minutes, interpolated from the (samples, minutes) points."""
    s, m = np.asarray(samples, dtype=float), np.asarray(minutes, dtype=float)
    if len(s) < 2 or not np.all(np.diff(s) > 0) or not np.all(np.diff(m) >= 0) or m[-1] <= 0:
        return
    top = ax.secondary_xaxis("top", functions=(lambda x: np.interp(x, s / 1000.0, m),
                                               lambda x: np.interp(x, m, s / 1000.0)))
    top.set_xlabel("training minutes")


def plot_scored_curve(doc: dict) -> bytes:
    """Four panels (radial MAE, surface p50, AR without ICP, AR with ICP) against thousands of
    samples; per object the network (solid, dots) and the untrained and mean-radius baselines
    (dashed, dotted)."""
    plt = pyplot()
    figs = FIGURES if doc["icp"] else FIGURES[:3]
    fig, axes = plt.subplots(1, len(figs), figsize=(4.2 * len(figs), 3.8), layout="constrained")
    xs = [p["samples"] / 1000.0 for p in doc["points"]]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, title) in zip(np.atleast_1d(axes), figs):
        for k, o in enumerate(doc["points"][0]["objects"]):
            c = colours[k % len(colours)]
            ax.plot(xs, [p["objects"][o][key] if p["objects"][o][key] is not None else np.nan for p in doc["points"]],
                    "o-", color=c, label=f"obj {o}")
            for name, style in (("untrained", "--"), ("mean-radius", ":")):
                v = doc["baselines"][name]["objects"][o][key]
                if v is not None:
                    ax.axhline(v, color=c, linestyle=style, linewidth=1,
                               label=f"obj {o} {name}" if key == figs[0][0] else None)
        ax.set_xlabel("training samples (thousands)")
        ax.set_title(title)
        _minutes_axis(ax, [p["samples"] for p in doc["points"]], [p["minutes"] for p in doc["points"]])
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle(f"{doc['run']} on {doc['dataset']}/{doc['split']} ({doc['images']} images)", fontsize=9)
    return png_bytes(fig)


def plot_validation_curves(docs: Sequence[dict], labels: Sequence[str]) -> bytes:
    """The training-time validation figures of several runs' curves (one curve document each):
    radial MAE and surface error p50 per object, against samples (top row) and training minutes
    (bottom row), each run in its colour, each object in its line style, the first run's
    mean-radius baselines in grey with the object's line style."""
    plt = pyplot()
    obj_ids = sorted({o for d in docs for o in d["baselines"]["mean-radius"]}, key=int)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), squeeze=False, layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", "-.", (0, (3, 1, 1, 1))]
    for col, (key, title) in enumerate(FIGURES[:2]):
        for row, xkey in enumerate(("samples", "minutes")):
            ax = axes[row][col]
            for r, (d, lab) in enumerate(zip(docs, labels)):
                c = colours[r % len(colours)]
                for k, o in enumerate(obj_ids):
                    pts = [p for p in d["points"] if o in p["validation"]]
                    x = [p["samples"] / 1000.0 if xkey == "samples" else p["train_seconds"] / 60.0 for p in pts]
                    y = [p["validation"][o][key] if p["validation"][o][key] is not None else np.nan for p in pts]
                    ax.plot(x, y, linestyle=styles[k % len(styles)], marker=".", color=c, label=f"{lab} obj {o}")
            for k, o in enumerate(obj_ids):
                v = docs[0]["baselines"]["mean-radius"].get(o, {}).get(key)
                if v is not None:
                    ax.axhline(v, color="grey", linestyle=styles[k % len(styles)], linewidth=0.8,
                               label=f"obj {o} each crop's mean radius ({labels[0]})" if row == 0 and col == 0 else None)
            ax.set_xlabel("training samples (thousands)" if xkey == "samples" else "training minutes")
            ax.set_title(f"validation {title}")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return png_bytes(fig)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.analysis.curve",
                                 description="Draw the validation learning curves of one or more runs on common axes.")
    ap.add_argument("runs", nargs="+", type=Path, help="run folders of dltpose.train --curve-every")
    ap.add_argument("--labels", help="comma-separated legend labels, one per run (default: the folder names)")
    ap.add_argument("--model", default=None, help="model name inside each run (default: its only curve)")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    a = ap.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [r.name for r in a.runs]
    if len(labels) != len(a.runs):
        ap.error(f"--labels names {len(labels)} runs, {len(a.runs)} given")
    docs = []
    for r in a.runs:
        curves = model_curves(r)
        if a.model is None and len(curves) > 1:
            raise DltposeError(f"{r}: several models have curves ({', '.join(curves)}): choose one with --model")
        name = a.model or next(iter(curves))
        if name not in curves:
            raise DltposeError(f"{r}: no learning curve of model {name!r} (it has {', '.join(curves)})")
        docs.append(curves[name])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_bytes(plot_validation_curves(docs, labels))
    note(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    run_cli(main)
