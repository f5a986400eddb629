"""Offline evaluation of a trained run on a real BOP test set (or any split in the BOP layout).

    python -m pipelines.evaluate_bop --run RUN_DIR --bop-path ROOT --dataset icbin [--split test]
        [--targets FILE] [--oracle-masks | --detections FILE] [--max-images N] [--workers K]
        [--device auto|cpu|cuda[:N]] [--out DIR]

Three stages, recorded like the main pipeline's (``DIR/stages/*.json``, ``DIR/pipeline.log``,
``DIR/config.yaml``; a rerun skips what is up to date), in ``DIR`` (default
``RUN_DIR/bop_eval/DATASET-SPLIT/``):

1. ``dltpose.infer`` on the images BOP's targets list (``--targets``, else the dataset's
   ``test_targets_bop19.json``, else its ``test_targets_bop24.json``, for any test split such as
   T-LESS's ``test_primesense``; else every image of the split) with the run's detector
   (``RUN_DIR/detector``), the detections of ``--detections FILE`` (BOP's JSON format, e.g. BOP's
   default detections) or, with ``--oracle-masks``, the split's ground-truth visible masks, and the
   run's networks (``RUN_DIR/models``); with and without ICP. The CSVs are named as BOP's
   submission system wants them, ``dltpose_DATASET-test.csv`` (and ``dltpose-noicp_...``) for every
   test split, and checked against its rules before they are written
   (:func:`dltpose.bop.results.check_submission`): ``DIR/results/``;
2. ``dltpose.eval`` of both CSVs -> ``DIR/eval/scores.json``, ``DIR/eval_noicp/scores.json``;
3. the report -> ``DIR/report.html``, ``DIR/report.md``, per object and per dataset beside the
   paper's Table 1 row for the dataset.

Before anything runs the BOP root is checked; a missing file stops with one line naming it, the
BOP archive that holds it (e.g. ``icbin_models.zip`` from https://bop.felk.cvut.cz/datasets/) and
where to unzip it (``ROOT``, giving ``ROOT/icbin/...``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from dltpose.bop.layout import BOP_PATH_ENV, bop_root, model_ids, models_info_path, scene_ids
from dltpose.bop.results import submission_split
from dltpose.bop.targets import TARGETS_FILES, default_targets
from dltpose import runs
from dltpose.cli import add_device_argument, check_output_dir, note, run_cli
from dltpose.datasets import BOP_DATASETS_PAGE
from dltpose.errors import DatasetNotFoundError, DltposeError
from pipelines.engine.graph import Context, Plan, Stage, lock_run_dir, run_stages
from pipelines.engine.runner import Console, RunLog, describe
from pipelines.stages import detector_checkpoint, evaluate_plan, infer_plan, report_step
from pipelines.train_from_synthetic import summary_line

def archive(dataset: str, what: str, split: str = "test") -> str:
    """The BOP archive holding ``what`` (base, models or the split) of ``dataset``."""
    if what == "split":
        return f"{dataset}_test_bop19.zip" if split == "test" else f"{dataset}_{split}.zip"
    return f"{dataset}_{what}.zip"


def _missing(root: Path, dataset: str, split: str, problems: list[tuple[str, str]]) -> DatasetNotFoundError:
    zips = []
    for _, z in problems:
        if z not in zips:
            zips.append(z)
    what = "; ".join(p for p, _ in problems)
    return DatasetNotFoundError(
        f"BOP data missing: {what}. Download {', '.join(zips)} from {BOP_DATASETS_PAGE} and unzip them into "
        f"{root} (giving {root / dataset}/models/, {root / dataset}/{split}/ ...)")


def check_bop_root(root: Path | None, dataset: str, split: str, targets: Path | None) -> Path | None:
    """Check that ``ROOT/DATASET`` holds what the evaluation reads; returns the targets file to
    use (None: every image of the split). Raises :class:`DatasetNotFoundError` naming every
    missing file and the archives to download."""
    if root is None:
        raise DatasetNotFoundError(
            f"no BOP root: pass --bop-path ROOT (or set {BOP_PATH_ENV}); for {dataset}'s real test set download "
            f"{archive(dataset, 'base')}, {archive(dataset, 'models')} and {archive(dataset, 'split', split)} from "
            f"{BOP_DATASETS_PAGE} and unzip them into ROOT (giving ROOT/{dataset}/models/, ROOT/{dataset}/{split}/ ...)")
    d = root / dataset
    problems: list[tuple[str, str]] = []
    if not root.is_dir():
        problems.append((f"the BOP root {root} does not exist", archive(dataset, "base")))
    models = d / "models"
    if not model_ids(models):
        problems.append((f"no models in {models} (obj_OBJID.ply)", archive(dataset, "models")))
    elif not models_info_path(models).is_file():
        problems.append((f"{models / 'models_info.json'} not found", archive(dataset, "models")))
    if not ((d / split).is_dir() and scene_ids(d / split)):
        problems.append((f"no scenes in {d / split}", archive(dataset, "split", split)))
    if targets is not None and not targets.is_file():
        raise DatasetNotFoundError(f"--targets {targets}: file not found")
    if problems:
        raise _missing(root, dataset, split, problems)
    if targets is None:
        found = default_targets(d, split)
        if found is None and submission_split(split) == "test":
            note(f"{d / TARGETS_FILES[0]} not found (it comes with {archive(dataset, 'base')}): evaluating every "
                 f"image of {d / split}")
        return found
    return targets


def check_run(run: Path, dataset: str, oracle_masks: bool) -> None:
    """Check that ``run`` holds trained networks (and a detector unless ``oracle_masks``, which
    stands for any source of masks other than the run's detector)."""
    if not runs.trained_model_dirs(run):
        raise DatasetNotFoundError(f"{run}: no trained networks (models/NAME/model.json); train them first with "
                                   f"python -m pipelines.train_from_synthetic --dataset {dataset} --out {run}")
    cfg_path = run / "config.yaml"
    if cfg_path.is_file():
        trained = (yaml.safe_load(cfg_path.read_text(encoding="utf-8")) or {}).get("dataset")
        if trained and trained != dataset:
            raise DltposeError(f"{run} was trained on {trained!r}, not {dataset!r}")
    if not oracle_masks and not runs.best_or_last(runs.detector_dir(run)).is_file():
        raise DatasetNotFoundError(f"{run}: no detector (detector/best.pt; the run used oracle masks): pass "
                                   "--oracle-masks to use the test set's ground-truth masks, or train one with "
                                   f"python -m pipelines.train_from_synthetic --out {run} infer.oracle_masks=false")


def _fingerprint(run: Path) -> list:
    """Size and modification time of the run's checkpoints (what inference loads)."""
    files = sorted([*runs.models_dir(run).glob("*/*.pt"), *runs.models_dir(run).glob(f"*/{runs.MODEL_CARD}"),
                    *runs.detector_dir(run).glob("*.pt")])
    return [[str(p.relative_to(run)), p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def _infer_plan(ctx: Context) -> Plan:
    c = ctx.cfg
    run_det = runs.detector_dir(c["run"])
    detector = None if c["oracle_masks"] or c["detections"] else detector_checkpoint(run_det, str(run_det))
    return infer_plan(c["run"], c["bop_path"], c["dataset"], c["split"], c["device"], detector=detector,
                      targets=c["targets"], max_images=c["max_images"], points=c["points"], overlays=c["overlays"],
                      detections=c["detections"], csv_split=submission_split(c["split"]))


def _evaluate_plan(ctx: Context) -> Plan:
    c = ctx.cfg
    return evaluate_plan(c["dataset"], c["bop_path"], c["split"], c["workers"], c["targets"],
                         csv_split=submission_split(c["split"]))


def _report_plan(ctx: Context) -> Plan:
    c = ctx.cfg
    title = f"DLTPose on {c['dataset']} {c['split']}: run {Path(c['run']).name}"
    # The training run's curves and frames belong in the report too: they live in --run, not here.
    return Plan([report_step(ctx.run_dir, title, train_dir=Path(c["run"]))], {"html": "report.html", "md": "report.md"})


def _infer_settings(c: Mapping[str, Any]) -> dict:
    keys = ("run", "bop_path", "dataset", "split", "targets", "oracle_masks", "detections", "max_images", "points",
            "overlays")
    out = {**{k: c[k] for k in keys}, "checkpoints": _fingerprint(Path(c["run"]))}
    if c["detections"]:
        st = Path(c["detections"]).stat()
        out["detections_file"] = [st.st_size, st.st_mtime_ns]
    return out


STAGES: tuple[Stage, ...] = (
    Stage("infer", (), _infer_settings, _infer_plan),
    Stage("evaluate", ("infer",), lambda c: {}, _evaluate_plan),
    Stage("report", ("infer", "evaluate"), lambda c: {}, _report_plan),
)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.evaluate_bop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="the run folder of pipelines.train_from_synthetic")
    ap.add_argument("--bop-path", help=f"BOP root holding DATASET/ (default: ${BOP_PATH_ENV})")
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--targets", type=Path, help=f"targets file (default for a test split: ROOT/DATASET/"
                                                 f"{TARGETS_FILES[0]}, else {TARGETS_FILES[1]})")
    ap.add_argument("--oracle-masks", action="store_true", help="ground-truth visible masks instead of the run's detector")
    ap.add_argument("--detections", type=Path, metavar="FILE",
                    help="2D detections in the BOP challenge's JSON format (e.g. BOP's default detections) instead "
                         "of the run's detector")
    ap.add_argument("--max-images", type=int, help="process at most this many images (quick checks)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes of dltpose.eval")
    add_device_argument(ap)
    ap.add_argument("--no-points", action="store_true", help="do not save per-instance surface points")
    ap.add_argument("--no-overlays", action="store_true", help="do not draw pose overlays")
    ap.add_argument("--out", type=Path, help="output folder (default RUN/bop_eval/DATASET-SPLIT)")
    ap.add_argument("--from-stage", choices=[s.name for s in STAGES], help="rerun this stage and the later ones")
    args = ap.parse_args(argv)
    if args.workers < 1 or (args.max_images is not None and args.max_images < 1):
        ap.error("--workers and --max-images must be >= 1")
    if args.detections is not None and args.oracle_masks:
        ap.error("--detections and --oracle-masks are two sources of masks: give one")
    detections = None
    if args.detections is not None:
        from dltpose.bop.detections import load_detections
        detections = args.detections.resolve()
        load_detections(detections)                  # checked before anything runs
    root = bop_root(args.bop_path)
    root = root.resolve() if root is not None else None
    targets = check_bop_root(root, args.dataset, args.split, args.targets.resolve() if args.targets else None)
    run = args.run.resolve()
    if not run.is_dir():
        raise DatasetNotFoundError(f"run folder {run} not found")
    check_run(run, args.dataset, args.oracle_masks or detections is not None)
    out = check_output_dir(args.out or run / "bop_eval" / f"{args.dataset}-{args.split}")
    cfg = {"run": str(run), "bop_path": str(root), "dataset": args.dataset, "split": args.split,
           "targets": str(targets) if targets else None, "oracle_masks": args.oracle_masks,
           "detections": str(detections) if detections else None,
           "max_images": args.max_images, "points": not args.no_points, "overlays": not args.no_overlays,
           "device": args.device, "workers": args.workers}
    lock = lock_run_dir(out)
    try:
        from dltpose.bop.fileio import write_text_atomic
        write_text_atomic(out / "config.yaml", "# python -m pipelines.evaluate_bop settings of this evaluation\n"
                          + yaml.safe_dump(cfg, sort_keys=False))
        console = Console()
        with RunLog(out / "pipeline.log") as log:
            cmd = [sys.executable, "-m", "pipelines.evaluate_bop", *(sys.argv[1:] if argv is None else argv)]
            log.event(f"evaluate_bop start: {describe(cmd)}")
            console.line(f"[evaluate_bop] {args.dataset} {args.split} from {root} with run {run}; output in {out}")
            code, _, line = run_stages("evaluate_bop", out, cfg, STAGES, log, console, args.from_stage, summary_line)
            if code:
                return code
        print(line, flush=True)
        return 0
    finally:
        lock.close()


if __name__ == "__main__":
    run_cli(main)
