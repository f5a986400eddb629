"""The run folder: where training, detection, inference and evaluation put their outputs.

::

    RUN/models/NAME/model.json     the model card (:mod:`dltpose.learn.model_card`)
    RUN/models/NAME/last.pt        checkpoint after every epoch; best.pt: lowest validation loss
    RUN/models/NAME/tb/            TensorBoard logs
    RUN/models/NAME/curve.json     the learning curve (``dltpose.train --curve-every``, :mod:`dltpose.train.curve`)
    RUN/models/NAME/curve/samples_NNNNNNNNN.pt   the weights at each of its points
    RUN/detector/last.pt, best.pt  the Mask R-CNN detector (:mod:`dltpose.detector.train`)
    RUN/results/METHOD_DATASET-SPLIT.csv          BOP'19 estimates (with ICP)
    RUN/results/METHOD-noicp_DATASET-SPLIT.csv    the same network outputs before ICP
    RUN/points/SCENE_IM_K.npz      per-instance surface points (``dltpose.infer --points``)
    RUN/overlays/SCENE_IM.png      pose overlays (``dltpose.infer --overlays``)
    RUN/eval/scores.json, RUN/eval_noicp/scores.json   ``dltpose.eval`` of the two CSVs
    RUN/diagnosis/diagnosis.json, error_budget.png     ``dltpose.analysis --run RUN --out RUN/diagnosis``

NAME is ``obj_OBJID`` (one network per object) or ``all`` (one for the whole dataset). Every
function takes the run folder as given (absolute or relative) and returns a path under it, so a
pipeline that runs commands inside RUN can pass ``"."`` and get relative paths. This module is the
only place that spells these names, as :mod:`dltpose.bop.layout` is for the BOP files.
"""
from __future__ import annotations

from pathlib import Path

MODELS = "models"
DETECTOR = "detector"
RESULTS = "results"
POINTS = "points"
OVERLAYS = "overlays"
EVAL, EVAL_NOICP = "eval", "eval_noicp"
DIAGNOSIS = "diagnosis"
MODEL_CARD = "model.json"
LAST, BEST = "last.pt", "best.pt"
CURVE, CURVE_DIR = "curve.json", "curve"
ALL_OBJECTS = "all"


def models_dir(run: str | Path) -> Path:
    return Path(run) / MODELS


def model_name(obj_ids: list[int], per_dataset: bool) -> str:
    """``all`` for a network trained on the whole dataset, else ``obj_OBJID`` of its one object."""
    if per_dataset:
        return ALL_OBJECTS
    (obj_id,) = obj_ids
    return f"obj_{int(obj_id):06d}"


def model_dir(run: str | Path, name: str) -> Path:
    return models_dir(run) / name


def model_card_path(model_folder: str | Path) -> Path:
    return Path(model_folder) / MODEL_CARD


def trained_model_dirs(run: str | Path) -> list[Path]:
    """``RUN/models/NAME`` folders that hold a model card, sorted by name."""
    d = models_dir(run)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if model_card_path(p).is_file())


def last_checkpoint(folder: str | Path) -> Path:
    return Path(folder) / LAST


def best_checkpoint(folder: str | Path) -> Path:
    return Path(folder) / BEST


def best_or_last(folder: str | Path) -> Path:
    """``best.pt`` when the folder holds it, else ``last.pt`` (a run stopped before validating)."""
    best = best_checkpoint(folder)
    return best if best.is_file() else last_checkpoint(folder)


def curve_path(model_folder: str | Path) -> Path:
    """The learning-curve document of one model (:mod:`dltpose.train.curve`)."""
    return Path(model_folder) / CURVE


def snapshot_path(model_folder: str | Path, samples: int) -> Path:
    """The weights of one model after ``samples`` training samples (a learning curve's point)."""
    return Path(model_folder) / CURVE_DIR / f"samples_{int(samples):09d}.pt"


def curve_plot_path(folder: str | Path) -> Path:
    """The learning-curve picture ``dltpose.analysis --curve --out DIR`` writes in DIR."""
    return Path(folder) / "curve.png"


def detector_dir(run: str | Path) -> Path:
    return Path(run) / DETECTOR


def results_dir(run: str | Path) -> Path:
    return Path(run) / RESULTS


def points_dir(run: str | Path) -> Path:
    return Path(run) / POINTS


def overlays_dir(run: str | Path) -> Path:
    return Path(run) / OVERLAYS


def eval_dir(run: str | Path, icp: bool = True) -> Path:
    """``RUN/eval`` (estimates after ICP) or ``RUN/eval_noicp`` (before)."""
    return Path(run) / (EVAL if icp else EVAL_NOICP)


def scores_path(eval_folder: str | Path) -> Path:
    return Path(eval_folder) / "scores.json"


def diagnosis_dir(run: str | Path) -> Path:
    return Path(run) / DIAGNOSIS


def diagnosis_path(diagnosis_folder: str | Path) -> Path:
    """The diagnosis document ``dltpose.analysis --out DIR`` writes in DIR."""
    return Path(diagnosis_folder) / "diagnosis.json"


def error_budget_plot_path(diagnosis_folder: str | Path) -> Path:
    return Path(diagnosis_folder) / "error_budget.png"
