"""The stages of ``python -m pipelines.train_from_synthetic`` and what each one runs.

=============  =====================================================================  ==============
stage          runs (in RUN_DIR)                                                      consumes
=============  =====================================================================  ==============
assets         copy the models (BOP root, else built-in) to ``assets/DATASET/``;      (the source
               ``dltpose.models_info --symmetries`` when models_info records none;    models' bytes)
               ``dltpose.keypoints`` -> ``assets/DATASET/keypoints/``
render_train   ``datagen.render --split train_pbr --out data``                        assets
render_test    ``datagen.render --split test --out data_test`` (its own seed)         assets
detector       ``dltpose.detector.train --out detector`` (not needed with oracle      render_train
               masks)
train          ``dltpose.train --out .`` -> ``models/NAME/``                          render_train
infer          ``dltpose.infer --also-without-icp`` on ``data_test`` ->               assets, render_test,
               ``results/``, ``points/``, ``overlays/``                               detector, train
evaluate       ``dltpose.eval`` of both CSVs -> ``eval/``, ``eval_noicp/``            infer, render_test
diagnose       ``dltpose.analysis --run .`` on ``data_test`` -> ``diagnosis/``          assets, render_test,
               (the network beside baselines; off with ``diagnose.enabled=false``)    train
report         ``pipelines.report.write_report`` -> ``report.html``, ``report.md``    every stage
=============  =====================================================================  ==============

Each stage's input hash covers its own configuration section (the keys that change what it
produces, see :mod:`pipelines.config`) and the input hashes of what it consumes; the first stage
also covers the dataset name and the SHA-256 of every source file it copies. Commands run with
RUN_DIR as their working folder and relative paths, so a run folder can be moved. This module
only builds command lines: every algorithm lives in the commands.
"""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import Any, Mapping

from dltpose.bop.layout import models_info_path
from dltpose import runs
from dltpose.learn.augment import AugmentConfig
from pipelines.config import hashed_section
from pipelines.engine.graph import Context, Plan, Stage, Step
from pipelines.engine.runner import RunLog

ASSETS, DATA, DATA_TEST = "assets", "data", "data_test"      # the pipeline's own folders in RUN_DIR
MODELS, DETECTOR = runs.MODELS, runs.DETECTOR               # dltpose's run layout (dltpose.runs)
TRAIN_SPLIT, TEST_SPLIT = "train_pbr", "test"
METHOD = "dltpose"
BLENDER_ONLY = ("samples", "denoise")


def results_csv(dataset: str, icp: bool = True, split: str = TEST_SPLIT) -> str:
    """``dltpose_DATASET-SPLIT.csv`` (with ICP) or ``dltpose-noicp_DATASET-SPLIT.csv``."""
    return f"{METHOD if icp else METHOD + '-noicp'}_{dataset}-{split}.csv"


# --- assets -------------------------------------------------------------------------------------

def _source(cfg: Mapping[str, Any]):
    from dltpose.datasets import open_dataset
    return open_dataset(cfg["dataset"], cfg["bop_path"])


def source_files(cfg: Mapping[str, Any]) -> dict[str, Path]:
    """The files the assets stage copies, keyed by their path under ``assets/DATASET/``: the
    models of the dataset's objects, models_info.json, the camera file and (custom datasets)
    dataset.yaml, where present."""
    src = _source(cfg)
    pre = src.preset
    out = {f"{pre.models_dir}/{src.model_path(o).name}": src.model_path(o) for o in src.obj_ids}
    info = models_info_path(src.models_dir)
    if info.is_file():
        out[f"{pre.models_dir}/models_info.json"] = info
    if src.dataset_dir is not None:
        for rel in (pre.camera_file, "dataset.yaml" if pre.custom else None):
            if rel and (src.dataset_dir / rel).is_file():
                out[rel] = src.dataset_dir / rel
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _assets_settings(cfg: Mapping[str, Any]) -> dict:
    src = _source(cfg)
    return {"dataset": cfg["dataset"], "builtin": src.builtin, "assets": hashed_section(cfg, "assets"),
            "files": {rel: _sha256(p) for rel, p in sorted(source_files(cfg).items())}}


def _needs_symmetries(cfg: Mapping[str, Any]) -> bool:
    mode = cfg["assets"]["symmetries"]
    if mode != "auto":
        return mode == "detect"
    src = _source(cfg)
    recorded = models_info_path(src.models_dir).is_file()
    # The built-in models' records are the project's own and final: a print can break the
    # symmetries of a shape (icbinprinted's cup), which detection from the geometry would restore.
    return not recorded or (not src.builtin and not any(info.is_symmetric for info in src.models_info.values()))


def _assets_plan(ctx: Context) -> Plan:
    cfg = ctx.cfg
    src = _source(cfg)
    name, models = src.name, f"{ASSETS}/{src.name}/{src.preset.models_dir}"
    files = source_files(cfg)

    def copy(log: RunLog) -> None:
        for rel, path in sorted(files.items()):
            dst = ctx.path(f"{ASSETS}/{name}/{rel}")
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(dst.name + ".tmp")
            shutil.copyfile(path, tmp)
            tmp.replace(dst)
        where = "the built-in stand-in models" if src.builtin else f"{src.dataset_dir}"
        log.output("assets", f"copied {len(files)} files from {where} to {ASSETS}/{name}/")

    steps = [Step(call=copy, label=f"copy the models of {name} to {ASSETS}/{name}/")]
    if _needs_symmetries(cfg):
        steps.append(Step("dltpose.models_info", ("--models", models, "--symmetries")))
    elif f"{src.preset.models_dir}/models_info.json" not in files:
        steps.append(Step("dltpose.models_info", ("--models", models)))
    a = cfg["assets"]
    kp = f"{ASSETS}/{name}/keypoints"
    steps.append(Step("dltpose.keypoints", ("--models", models, "--method", a["keypoints"], "--num",
                                            str(a["num_keypoints"]), "--seed", str(a["seed"]), "--out", kp)))
    return Plan(steps, {"root": ASSETS, "models": models, "keypoints": kp}, [ASSETS])


# --- rendering ----------------------------------------------------------------------------------

def _render_settings(section: str):
    def settings(cfg: Mapping[str, Any]) -> dict:
        s = hashed_section(cfg, section)
        if s["renderer"] != "blender":
            s = {k: v for k, v in s.items() if k not in BLENDER_ONLY}
        if s.get("textures") is None:        # unset: the hash of runs from before the key existed
            s.pop("textures", None)
        return s
    return settings


def _render_plan(section: str, out: str, split: str):
    def plan(ctx: Context) -> Plan:
        c, name = ctx.cfg[section], ctx.cfg["dataset"]
        args = ["--dataset", name, "--bop-path", ASSETS, "--keypoints", f"{ASSETS}/{name}/keypoints", "--out", out,
                "--split", split, "--scenes", c["scenes"], "--frames-per-scene", c["frames_per_scene"],
                "--renderer", c["renderer"], "--seed", c["seed"], "--image-scale", c["image_scale"],
                "--workers", c["workers"]]
        if c["renderer"] == "blender":
            args += ["--samples", c["samples"], "--denoise", c["denoise"]]
        if c["gl"]:
            args += ["--gl", c["gl"]]
        if c["textures"]:
            args += ["--textures", c["textures"]]
        return Plan([Step("datagen.render", tuple(str(a) for a in args))],
                    {"root": out, "split": f"{out}/{name}/{split}"}, [out])
    return plan


# --- training -----------------------------------------------------------------------------------

def _optional(args: list, flag: str, value: Any) -> None:
    if value is not None:
        args += [flag, value]


def _detector_needed(cfg: Mapping[str, Any]) -> str | None:
    return "infer.oracle_masks is true" if cfg["infer"]["oracle_masks"] else None


def _detector_plan(ctx: Context) -> Plan:
    c, name = ctx.cfg["detector"], ctx.cfg["dataset"]
    args: list = ["--data", DATA, "--dataset", name, "--split", TRAIN_SPLIT, "--backbone", c["backbone"],
                  "--epochs", c["epochs"], "--batch-size", c["batch_size"], "--optimizer", c["optimizer"],
                  "--min-size", c["min_size"], "--max-size", c["max_size"], "--rois-per-image", c["rois_per_image"],
                  "--box-head-dim", c["box_head_dim"], "--val-fraction", c["val_fraction"], "--seed", c["seed"],
                  "--workers", c["workers"], "--out", DETECTOR]
    _optional(args, "--lr", c["lr"])
    _optional(args, "--max-steps", c["max_steps"])
    _optional(args, "--pretrained-backbone", c["pretrained_backbone"])
    if ctx.cfg["device"] != "auto":
        args += ["--device", ctx.cfg["device"]]
    last = str(runs.last_checkpoint(DETECTOR))
    if ctx.resume and ctx.path(last).is_file():
        args.append("--resume")
    return Plan([Step("dltpose.detector.train", tuple(str(a) for a in args))], {"checkpoint": last}, [DETECTOR])


def _train_plan(ctx: Context) -> Plan:
    c, name = ctx.cfg["train"], ctx.cfg["dataset"]
    args: list = ["--data", DATA, "--dataset", name, "--split", TRAIN_SPLIT]
    if c["per_dataset"]:
        args.append("--per-dataset")
    args += ["--backbone", c["backbone"]]
    _optional(args, "--decoder-width", c["decoder_width"])
    args += ["--crop-size", c["crop_size"], "--input", c["input"], "--head", c["head"], "--batch-size", c["batch_size"], "--epochs", c["epochs"]]
    _optional(args, "--max-steps", c["max_steps"])
    args += ["--lr", c["lr"], "--patience", c["patience"], "--val-fraction", c["val_fraction"],
             "--min-visib", c["min_visib"], "--mix-images", c["mix_images"], "--workers", c["workers"], "--store-mb", c["store_mb"],
             "--seed", c["seed"],
             "--pseudo-symmetries", c["pseudo_symmetries"], "--schedule", c["schedule"], "--device", ctx.cfg["device"]]
    if c["radial_twins"]:
        args.append("--radial-twins")
    if c["precision"] != "fp32":
        args += ["--precision", c["precision"]]
    _optional(args, "--pretrained", c["pretrained"])
    _optional(args, "--curve-every", c["curve_every"])
    if not c["augment"]:
        args.append("--no-augment")
    elif c["augment_set"].strip():
        args += ["--augment-set", *(f"{k}={v:g}" for k, v in AugmentConfig.parse_settings(c["augment_set"]).items())]
    args += ["--out", "."]
    if ctx.resume:
        args.append("--resume")
    args = [str(a) for a in args]
    if c["nproc_per_node"] > 1:       # torchrun on this node: DistributedDataParallel, rank 0 writes
        step = Step("torch.distributed.run", ("--standalone", "--nproc-per-node", str(c["nproc_per_node"]),
                                              "-m", "dltpose.train", *args))
    else:
        step = Step("dltpose.train", tuple(args))
    return Plan([step], {"models": MODELS}, [MODELS])


# --- inference, evaluation, report --------------------------------------------------------------

def detector_checkpoint(folder: Path, shown_as: str) -> str:
    """``SHOWN_AS/best.pt`` when ``folder`` holds it, else ``SHOWN_AS/last.pt``."""
    return str(Path(shown_as) / runs.best_or_last(folder).name)


def infer_plan(run: str, data: str, dataset: str, split: str, device: str, *, detector: str | None,
               score_thresh: float | None = None, targets: str | None = None, max_images: int | None = None,
               points: bool = False, overlays: bool = False, seed: int | None = None, detections: str | None = None,
               csv_split: str | None = None) -> Plan:
    """``dltpose.infer`` with and without ICP on ``data/dataset/split`` into ``results/`` (paths
    relative to the stage's run folder), the CSVs named with ``csv_split`` (default ``split``);
    ``detections`` a BOP detections file, else ``detector`` (None: oracle masks). Shared by the
    pipeline and :mod:`pipelines.evaluate_bop`."""
    csv_split = csv_split or split
    csv = str(runs.results_dir(".") / results_csv(dataset, split=csv_split))
    args: list = ["--run", run, "--data", data, "--dataset", dataset, "--split", split, "--also-without-icp"]
    _optional(args, "--seed", seed)
    args += ["--device", device]
    _optional(args, "--targets", targets or None)
    if detections is not None:
        args += ["--detections", detections]
        _optional(args, "--score-thresh", score_thresh)
    elif detector is None:
        args.append("--oracle-masks")
    else:
        args += ["--detector", detector]
        _optional(args, "--score-thresh", score_thresh)
    _optional(args, "--max-images", max_images)
    if points:
        args += ["--points", runs.POINTS]
    if overlays:
        args += ["--overlays", runs.OVERLAYS]
    args += ["--out", csv]
    return Plan([Step("dltpose.infer", tuple(str(a) for a in args))],
                {"results": csv, "results_noicp": str(runs.results_dir(".") / results_csv(dataset, False, csv_split))},
                [runs.RESULTS, runs.POINTS, runs.OVERLAYS])


def evaluate_plan(dataset: str, bop_path: str, split: str, workers: int, targets: str | None = None,
                  csv_split: str | None = None) -> Plan:
    """``dltpose.eval`` of both CSVs of :func:`infer_plan` into ``eval/`` and ``eval_noicp/``."""
    steps = []
    for icp in (True, False):
        args = ["--results", str(runs.results_dir(".") / results_csv(dataset, icp, csv_split or split)),
                "--bop-path", bop_path,
                "--dataset", dataset, "--split", split, "--workers", str(workers), "--out", str(runs.eval_dir(".", icp))]
        _optional(args, "--targets", targets or None)
        steps.append(Step("dltpose.eval", tuple(args)))
    return Plan(steps, {"scores": str(runs.scores_path(runs.eval_dir(".", True))),
                        "scores_noicp": str(runs.scores_path(runs.eval_dir(".", False)))},
                [runs.EVAL, runs.EVAL_NOICP])


def _infer_plan(ctx: Context) -> Plan:
    c = ctx.cfg["infer"]
    detector = None if c["oracle_masks"] else detector_checkpoint(ctx.path(DETECTOR), DETECTOR)
    return infer_plan(".", DATA_TEST, ctx.cfg["dataset"], TEST_SPLIT, ctx.cfg["device"], detector=detector,
                      score_thresh=c["score_thresh"], max_images=c["max_images"], points=c["points"],
                      overlays=c["overlays"], seed=c["seed"])


def _evaluate_plan(ctx: Context) -> Plan:
    return evaluate_plan(ctx.cfg["dataset"], DATA_TEST, TEST_SPLIT, ctx.cfg["evaluate"]["workers"])


def _diagnose_needed(cfg: Mapping[str, Any]) -> str | None:
    return None if cfg["diagnose"]["enabled"] else "diagnose.enabled is false"


def _diagnose_plan(ctx: Context) -> Plan:
    c = ctx.cfg["diagnose"]
    args: list = ["--run", ".", "--data", DATA_TEST, "--dataset", ctx.cfg["dataset"], "--split", TEST_SPLIT,
                  "--seed", c["seed"], "--device", ctx.cfg["device"], "--out", runs.DIAGNOSIS]
    _optional(args, "--max-images", c["max_images"])
    if c["error_budget"]:
        args.append("--error-budget")
    return Plan([Step("dltpose.analysis", tuple(str(a) for a in args))],
                {"diagnosis": str(runs.diagnosis_path(runs.DIAGNOSIS))}, [runs.DIAGNOSIS])


def report_step(run_dir: Path, title: str | None, eval_dir: Path | None = None, train_dir: Path | None = None) -> Step:
    """The step that writes the report with :func:`pipelines.report.write_report` (imported when
    it runs; without that module the step logs that no report was written); ``train_dir``: the run
    folder with the trained models and training data, when not ``run_dir``."""
    def write(log: RunLog) -> None:
        try:
            from pipelines.report import write_report
        except ImportError as exc:
            log.output("report", f"pipelines.report is not available ({exc}): no report written")
            return
        from dltpose.errors import DltposeError
        try:
            html, md = write_report(run_dir, eval_dir=eval_dir, title=title, train_dir=train_dir)
        except DltposeError:
            raise
        except Exception as exc:  # a report bug must fail the stage with one line, not the pipeline
            raise DltposeError(f"pipelines.report.write_report raised {type(exc).__name__}: {exc}") from exc
        log.output("report", f"wrote {html} and {md}")
    return Step(call=write, label="pipelines.report.write_report")


def _report_plan(ctx: Context) -> Plan:
    return Plan([report_step(ctx.run_dir, ctx.cfg["report"]["title"])], {"html": "report.html", "md": "report.md"})


def _section(name: str):
    return lambda cfg: hashed_section(cfg, name)


STAGES: tuple[Stage, ...] = (
    Stage("assets", (), _assets_settings, _assets_plan),
    Stage("render_train", ("assets",), _render_settings("render_train"), _render_plan("render_train", DATA, TRAIN_SPLIT)),
    Stage("render_test", ("assets",), _render_settings("render_test"), _render_plan("render_test", DATA_TEST, TEST_SPLIT)),
    Stage("detector", ("render_train",), _section("detector"), _detector_plan, _detector_needed),
    Stage("train", ("render_train",), _section("train"), _train_plan),
    Stage("infer", ("assets", "render_test", "detector", "train"), _section("infer"), _infer_plan),
    Stage("evaluate", ("infer", "render_test"), _section("evaluate"), _evaluate_plan),
    Stage("diagnose", ("assets", "render_test", "train"), _section("diagnose"), _diagnose_plan, _diagnose_needed),
    Stage("report", ("assets", "render_train", "render_test", "detector", "train", "infer", "evaluate", "diagnose"),
          _section("report"), _report_plan),
)
STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
