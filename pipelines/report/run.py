"""Reading what a pipeline left in a run folder, for the report: configuration, scores, the
paper's published numbers, stage records, trained models (``model.json`` and the training
history in ``last.pt``), surface points, overlays, generated frames and the log. Every path the
report reads is built here; nothing is computed beyond picking values out of files."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dltpose.assets import PAPER_RESULTS as PAPER_RESULTS_FILE
from dltpose import runs
from dltpose.errors import DltposeError
from dltpose.learn.model_card import ModelCard
from pipelines.report.document import NOT_RECORDED

PAPER_RESULTS = PAPER_RESULTS_FILE


def load_yaml(path: Path) -> Any:
    import yaml
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def load_json(path: Path) -> Any:
    from dltpose.bop.fileio import load_json as _load
    return _load(path)


def find_key(cfg: Any, *names: str) -> tuple[bool, Any]:
    """Breadth-first search of nested dicts for the first key in ``names``: (found, value)."""
    level = [cfg]
    while level:
        nxt = []
        for d in level:
            if not isinstance(d, dict):
                continue
            for n in names:
                if n in d:
                    return True, d[n]
            nxt += [d[k] for k in sorted(d, key=str) if isinstance(d[k], dict)]
        level = nxt
    return False, None


def reason(exc: BaseException) -> str:
    """Why reading something failed, in one line (the message alone for the project's own errors)."""
    return f"{type(exc).__name__}: {exc}" if not isinstance(exc, DltposeError) else str(exc)


@dataclass
class Run:
    """What the report reads up front: the run's folders, its configuration and both scores
    (``scores["icp"]``, ``scores["noicp"]``: a scores.json as a dict, or None with the reason in
    ``score_errors``), and the paper's numbers."""
    run_dir: Path
    eval_icp: Path
    eval_noicp: Path
    train_dir: Path                 # where models/ and data/ are (the run folder unless told)
    config: dict | None = None
    config_error: str | None = None
    scores: dict[str, dict | None] = field(default_factory=dict)
    score_errors: dict[str, str] = field(default_factory=dict)
    paper: dict = field(default_factory=dict)
    paper_error: str | None = None


def eval_dirs(run_dir: Path, eval_dir: Path | None) -> tuple[Path, Path]:
    """(folder of the ICP scores.json, folder of the no-ICP one). ``eval_dir`` may be the ICP
    folder itself (holding scores.json; no-ICP in the sibling ``<name>_noicp``) or a folder
    holding ``eval/`` and ``eval_noicp/``; None means RUN_DIR holds them."""
    base = run_dir if eval_dir is None else Path(eval_dir)
    if eval_dir is not None and (base / "scores.json").is_file():
        return base, base.with_name(base.name + "_noicp")
    return base / "eval", base / "eval_noicp"


def config_path(run_dir: Path) -> Path:
    return run_dir / "config.yaml"


def read_run(run_dir: Path, eval_dir: Path | None, train_dir: Path | None = None) -> Run:
    """The :class:`Run` of ``run_dir``; a missing or broken file becomes its reason, never an error."""
    icp, noicp = eval_dirs(run_dir, eval_dir)
    run = Run(run_dir, icp, noicp, Path(train_dir) if train_dir is not None else run_dir)
    cfg_path = config_path(run_dir)
    if cfg_path.is_file():
        try:
            c = load_yaml(cfg_path)
            run.config = c if isinstance(c, dict) else {"value": c}
        except Exception as exc:  # a broken file is reported, not fatal
            run.config_error = reason(exc)
    else:
        run.config_error = f"no {cfg_path.name} in {run_dir}"
    for key, d in (("icp", icp), ("noicp", noicp)):
        p = d / "scores.json"
        if not p.is_file():
            run.scores[key], run.score_errors[key] = None, f"no {p}"
            continue
        try:
            s = load_json(p)
            if not isinstance(s, dict) or "AR" not in s:
                raise ValueError(f"{p} holds no 'AR' score")
            run.scores[key] = s
        except Exception as exc:
            run.scores[key], run.score_errors[key] = None, reason(exc)
    try:
        p = load_yaml(PAPER_RESULTS)
        run.paper = p if isinstance(p, dict) else {}
    except Exception as exc:
        run.paper_error = reason(exc)
    return run


def paper_score(entry: dict | None, part: str, key: str = "AR"):
    """One number of a dataset's (or object's) entry of ``paper_results.yaml``: ``part`` is
    ``with_icp`` or ``without_icp``; None when not recorded."""
    block = (entry or {}).get(part)
    return block.get(key) if isinstance(block, dict) else None


def generated_datasets(run: Run) -> list[Path]:
    """``TRAIN_DIR/data/DATASET`` folders that hold a ``train_pbr`` split, sorted."""
    return sorted(p for p in (run.train_dir / "data").glob("*") if (p / "train_pbr").is_dir())


def dataset(run: Run) -> str | None:
    """The dataset name: from the scores' meta, else the configuration, else the generated data."""
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        if s and isinstance(s.get("meta"), dict) and s["meta"].get("dataset"):
            return str(s["meta"]["dataset"])
    found, v = find_key(run.config, "dataset")
    if found and isinstance(v, str):
        return v
    data = [p.name for p in generated_datasets(run)]
    return data[0] if data else None


def split(run: Run) -> str | None:
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        if s and isinstance(s.get("meta"), dict) and s["meta"].get("split"):
            return str(s["meta"]["split"])
    found, v = find_key(run.config, "split", "test_split", "eval_split")
    return str(v) if found and v is not None else None


def data_source(run: Run) -> str:
    """Where the object models came from, as a phrase for the summary."""
    found, bop = find_key(run.config, "bop_path", "bop_root")
    if found and bop:
        return f"BOP root {bop}"
    if found:
        return "built-in stand-in models (no BOP root)"
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        m = s.get("meta") if s else None
        if isinstance(m, dict) and m.get("models"):
            return f"models from {m['models']}"
    return NOT_RECORDED


def stage_files(run_dir: Path) -> list[Path]:
    """``RUN_DIR/stages/*.json``, sorted."""
    return sorted((run_dir / "stages").glob("*.json"))


def stage_records(run_dir: Path) -> list[dict]:
    return [load_json(p) for p in stage_files(run_dir)]


def points_files(run: Run) -> list[Path]:
    """``RUN_DIR/points/*.npz`` (``dltpose.infer --points``), sorted."""
    return sorted((run.run_dir / "points").glob("*.npz"))


def instance_points(files: list[Path]) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray] | None]]:
    """Per instance file, in order: (obj_id, (predicted object-frame points (N, 3) mm, their true
    positions (N, 3) mm)), or (obj_id, None) when the file holds no ground truth."""
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            obj = int(np.asarray(z["obj_id"]).reshape(-1)[0])
            if "true_obj_pts_mm" not in z.files:
                yield obj, None
                continue
            yield obj, (z["obj_pts_mm"], z["true_obj_pts_mm"])


def model_dirs(run: Run) -> list[Path]:
    """``TRAIN_DIR/models/NAME`` folders that hold a model card, sorted."""
    return runs.trained_model_dirs(run.train_dir)


def load_model_card(model_dir: Path) -> ModelCard:
    """``MODEL_DIR/model.json`` as written by ``dltpose.train``."""
    return ModelCard.load(runs.model_card_path(model_dir))


def training_history(model_dir: Path) -> tuple[list[dict] | None, str | None]:
    """(the per-epoch ``history`` saved in ``MODEL_DIR/last.pt``, None) or (None, why it is not
    available)."""
    ck = runs.last_checkpoint(model_dir)
    if not ck.is_file():
        return None, f"no {ck.name} in {model_dir}"
    try:
        import torch
        return list(torch.load(ck, map_location="cpu", weights_only=True).get("history") or []), None
    except Exception as exc:
        return None, reason(exc)


def overlay_files(run: Run) -> list[Path]:
    """``RUN_DIR/overlays/*.png`` (``dltpose.infer --overlays``), sorted."""
    return sorted((run.run_dir / "overlays").glob("*.png"))


def frames_with_gt(split_dir: Path) -> tuple[list[tuple[int, int]], int]:
    """((scene id, image id) of every frame of a BOP split folder's complete scenes with both an RGB
    image and a ground-truth EXR, the number of those scenes)."""
    from dltpose.bop import layout

    frames = []
    scenes = layout.complete_scene_ids(split_dir)
    for sid in scenes:
        sd = layout.scene_dir(split_dir, sid)
        ims = {int(p.stem) for ext in (".png", ".jpg") for p in (sd / "rgb").glob("*" + ext) if p.stem.isdigit()}
        frames += [(sid, im) for im in sorted(ims) if layout.gt_exr_path(sd, im).is_file()]
    return frames, len(scenes)


def log_path(run: Run) -> Path:
    return run.run_dir / "pipeline.log"


def diagnosis(run: Run) -> tuple[dict | None, str | None]:
    """(the diagnosis document of ``dltpose.analysis``, None) or (None, why it is not available)."""
    path = runs.diagnosis_path(runs.diagnosis_dir(run.run_dir))
    if not path.is_file():
        return None, f"no {path.relative_to(run.run_dir)} in {run.run_dir} (the diagnose stage did not run)"
    try:
        doc = load_json(path)
    except Exception as exc:
        return None, reason(exc)
    if not isinstance(doc, dict) or not isinstance(doc.get("objects"), dict):
        return None, f"{path}: not a diagnosis document (no 'objects')"
    return doc, None
