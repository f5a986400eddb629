"""The report's sections, in order, each built from a :class:`~pipelines.report.run.Run`:
summary, pose accuracy (BOP'19), recall vs threshold (Fig. 6), surface-point accuracy (Fig. 5),
training, the diagnosis of the network, pose overlays, generated training data, stages,
configuration, pipeline log. A section whose inputs are missing or broken says ``not available:
<reason>``; a section that fails to build says why, and the other sections still come."""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from dltpose import runs
import pipelines.report.run as R
from pipelines.report.document import (NOT_RECORDED, Image, Section, Table, fmt_score, fmt_seconds, not_available,
                                       slug)
from pipelines.report.plots import plot_recall_sweep, plot_training, recall_curves

LOG_TAIL_LINES = 30
MAX_OVERLAYS = 4
MAX_FRAMES = 3

# (column title, key in scores.json), the order of dltpose.eval's own table.
SCORE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("AR", "AR"), ("AR_VSD", "AR_VSD"), ("AR_MSSD", "AR_MSSD"), ("AR_MSPD", "AR_MSPD"),
    ("ADD(-S)", "ADD(-S)"), ("AUC ADD-S", "AUC_ADD-S"), ("AUC ADD(-S)", "AUC_ADD(-S)"))


def _section_headline(run: R.Run) -> Section:
    s = Section("Summary")
    ds = R.dataset(run)
    total = NOT_RECORDED
    try:
        st = R.stage_records(run.run_dir)
        secs = [float(x["seconds"]) for x in st if x.get("seconds") is not None]
        if secs:
            total = f"{fmt_seconds(sum(secs))} ({sum(secs):.1f} s over {len(secs)} stages)"
    except Exception:
        pass
    rows = [["AR with ICP", fmt_score(run.scores["icp"]["AR"]) if run.scores.get("icp")
             else not_available(run.score_errors["icp"])],
            ["AR without ICP", fmt_score(run.scores["noicp"]["AR"]) if run.scores.get("noicp")
             else not_available(run.score_errors["noicp"])],
            ["dataset", ds or NOT_RECORDED],
            ["split", R.split(run) or NOT_RECORDED],
            ["data from", R.data_source(run)],
            ["total time", total],
            ["run folder", run.run_dir.name]]
    if ds and isinstance(run.paper.get(ds), dict):
        rows.insert(2, ["AR in the paper (with / without ICP)",
                        f"{fmt_score(R.paper_score(run.paper[ds], 'with_icp'))} / "
                        f"{fmt_score(R.paper_score(run.paper[ds], 'without_icp'))}"])
    return s.add(Table(["", "value"], rows))


def _score_row(label: str, s: dict) -> list[str]:
    return [label] + [fmt_score(s.get(k)) for _, k in SCORE_COLUMNS] + [str(int(s.get("n_targets", 0)))]


def _section_scores(run: R.Run) -> Section:
    s = Section("Pose accuracy (BOP'19)")
    ds = R.dataset(run)
    paper = run.paper.get(ds) if ds else None
    if run.paper_error:
        s.add(not_available(f"paper numbers: {run.paper_error}"))
        paper = {}
    elif not isinstance(paper, dict):
        s.add(f"Paper numbers for {ds or 'this dataset'}: {NOT_RECORDED} (no entry in {R.PAPER_RESULTS.name}).")
        paper = {}
    else:
        s.add(f"Paper numbers: {paper.get('source') or NOT_RECORDED}"
              + (f"; setting: {paper['setting']}" if paper.get("setting") else "") + ".")
    s.add("Scores are fractions in [0, 1] (3 decimals); the 'all' row pools every target instance.")
    icp, noicp = run.scores.get("icp"), run.scores.get("noicp")
    s.add(Table(["metric", "with ICP", "without ICP", "paper with ICP", "paper without ICP"],
                [[title, fmt_score(icp.get(k)) if icp else "not available",
                  fmt_score(noicp.get(k)) if noicp else "not available",
                  fmt_score(R.paper_score(paper, "with_icp", k)), fmt_score(R.paper_score(paper, "without_icp", k))]
                 for title, k in SCORE_COLUMNS]
                + [["targets", str(int(icp.get("n_targets", 0))) if icp else "not available",
                    str(int(noicp.get("n_targets", 0))) if noicp else "not available", "", ""]],
                caption="Dataset level"))
    paper_obj = paper.get("per_object") or {}
    for key, label, part in (("icp", "with ICP", "with_icp"), ("noicp", "without ICP", "without_icp")):
        sc = run.scores.get(key)
        if sc is None:
            s.add(not_available(f"scores {label}: {run.score_errors[key]}"))
            continue
        per = sc.get("per_object") or {}
        rows = []
        for obj in sorted(per, key=lambda o: int(o)):
            po = paper_obj.get(int(obj), paper_obj.get(str(obj))) or {}
            rows.append(_score_row(str(obj), per[obj]) + [fmt_score(R.paper_score(po, part))])
        rows.append(_score_row("all", sc) + [fmt_score(R.paper_score(paper, part))])
        s.add(Table(["obj"] + [t for t, _ in SCORE_COLUMNS] + ["targets", "paper AR"], rows,
                    caption=f"Per object, {label}"))
    return s


def _section_recall(run: R.Run) -> Section:
    s = Section("Recall vs threshold (Fig. 6)")
    curves = {}
    for key, label, part in (("icp", "with ICP", "with_icp"), ("noicp", "without ICP", "without_icp")):
        sc = run.scores.get(key)
        if sc is None:
            s.add(not_available(f"{label}: {run.score_errors[key]}"))
            continue
        curves[label] = recall_curves(sc)
    if not curves:
        return s
    s.add(Image("recall_sweep.png", plot_recall_sweep(curves),
                "Recall against the error threshold: MSSD (fraction of the diameter), MSPD (px at width 640), "
                "VSD (mean over the 10 tau values)"))
    rows = []
    for label, c in curves.items():
        for metric in ("MSSD", "MSPD", "VSD"):
            x, y = c[metric]
            rows.append([f"{metric} {label}"] + [fmt_score(v) for v in y])
    n = max(len(c[m][0]) for c in curves.values() for m in c)
    s.add(Table(["curve"] + [f"th{i + 1}" for i in range(n)], rows,
                caption="Recall at each threshold (MSSD and VSD: 0.05 ... 0.5; MSPD: 5 ... 50 px)"))
    return s


def _section_surface(run: R.Run, tmp: Path) -> Section:
    from dltpose.analysis import PERCENTILES, percentile_table, plot_surface_error, surface_errors

    s = Section("Surface-point accuracy (Fig. 5)")
    files = R.points_files(run)
    if not files:
        return s.add(not_available(f"no points/*.npz in {run.run_dir}"))
    errs: dict[int, list[np.ndarray]] = {}
    n_inst: dict[int, int] = {}
    no_gt = 0
    for obj, pts in R.instance_points(files):
        if pts is None:
            no_gt += 1
            continue
        errs.setdefault(obj, []).append(surface_errors(*pts))
        n_inst[obj] = n_inst.get(obj, 0) + 1
    if no_gt:
        s.add(f"{no_gt} of {len(files)} instance files hold no ground-truth points and are left out.")
    if not errs:
        return s.add(not_available("no instance file holds ground-truth points (true_obj_pts_mm)"))
    s.add("Error between each predicted object-frame surface point and its true position (mm), "
          "pooled over the instances of each object.")
    rows, images = [], []
    for obj in sorted(errs):
        e = np.concatenate(errs[obj])
        t = percentile_table(e)
        rows.append([str(obj), str(n_inst[obj]), str(t["count"])] + [f"{t[f'p{p}']:.2f}" for p in PERCENTILES]
                    + [f"{100.0 * t['fraction_below_10mm']:.1f}"])
        out = plot_surface_error({f"obj {obj} ({n_inst[obj]} instances)": e}, tmp / f"surface_{obj}.png",
                                 f"obj {obj}: surface error of the predicted points")
        images.append(Image(f"surface_error_obj_{obj:06d}.png", out.read_bytes(),
                            f"Object {obj}: surface error (mm) against the fraction of points sorted by error"))
    s.add(Table(["obj", "instances", "points"] + [f"p{p} (mm)" for p in PERCENTILES] + ["< 10 mm (%)"], rows,
                caption="Surface error percentiles"))
    return s.add(*images)


def _section_training(run: R.Run) -> Section:
    s = Section("Training")
    dirs = R.model_dirs(run)
    if not dirs:
        return s.add(not_available(f"no models/*/model.json in {run.train_dir}"))
    rows, blocks = [], []
    for d in dirs:
        try:
            m = R.load_model_card(d)
        except Exception as exc:
            blocks.append(not_available(f"{d.name}: {R.reason(exc)}"))
            continue
        net = m.network
        params = m.parameters
        name = m.name or d.name
        history, why = R.training_history(d)
        vals = [float(h["val_loss"]) for h in history or [] if h.get("val_loss") is not None]
        secs = [float(h["seconds"]) for h in history or [] if h.get("seconds") is not None]
        rows.append([name, m.dataset or NOT_RECORDED, ", ".join(str(o) for o in m.obj_ids),
                     str(net.get("backbone", NOT_RECORDED)), str(net.get("n_keypoints", NOT_RECORDED)),
                     str(m.crop_size), f"{int(params):,}" if params else NOT_RECORDED,
                     str(len(history)) if history is not None else "not available",
                     f"{min(vals):.4f}" if vals else "not available",
                     fmt_seconds(sum(secs)) if secs else "not available"])
        if history:
            blocks.append(Image(f"training_{slug(name) or 'model'}.png", plot_training(name, history),
                                f"{name}: train and validation loss per epoch"))
        else:
            blocks.append(not_available(f"training curves of {name}: {why or 'empty history in last.pt'}"))
    s.add(Table(["model", "dataset", "objects", "backbone", "keypoints", "crop", "parameters", "epochs",
                 "best val loss", "train time"], rows))
    return s.add(*blocks)


def _num(v, fmt: str) -> str:
    return format(float(v), fmt) if isinstance(v, (int, float)) else NOT_RECORDED


def _section_diagnosis(run: R.Run) -> Section:
    s = Section("Diagnosis: the network beside baselines")
    doc, why = R.diagnosis(run)
    if doc is None:
        return s.add(not_available(why))
    s.add(f"{doc.get('images', '?')} test image(s), ground-truth masks, the same crops for every predictor "
          "(docs/training.md, \"Diagnosis\"): the trained network, the same network untrained, each crop's true "
          "mean radius, and the training targets (the pose stage's upper bound). Lengths in mm; rotation and "
          "translation errors before ICP, symmetry-aware; spread: predicted / true spread of the surface points.")
    cols = ["object", "predictor", "radial MAE", "surface p50", "RANSAC ok", "rot. err. p50 (deg)",
            "t err. p50", "spread", "rigid residual", "AR", "AR without ICP"]
    rows = []
    for o, block in doc["objects"].items():
        for name, p in (block.get("predictors") or {}).items():
            surf = p.get("surface_error_mm") or {}
            rows.append([str(o), name, _num(p.get("radial_mae_mm_mean"), ".1f"), _num(surf.get("p50"), ".1f"),
                         _num(p.get("ransac_success"), ".2f"), _num(p.get("rotation_error_deg_p50"), ".1f"),
                         _num(p.get("translation_error_mm_p50"), ".1f"), _num(p.get("spread_ratio_p50"), ".2f"),
                         _num(p.get("rigid_residual_mm_p50"), ".1f"), fmt_score(p.get("AR")),
                         fmt_score(p.get("AR_noicp"))])
    s.add(Table(cols, rows))
    eb = doc.get("error_budget")
    if isinstance(eb, dict) and isinstance(eb.get("objects"), dict):
        sig = [float(x) for x in eb.get("sigmas_mm", [])]
        brows = []
        for o, b in eb["objects"].items():
            r = b.get("rows") or {}
            ars = [fmt_score((r.get("oracle") or {}).get("AR_noicp"))]
            ars += [fmt_score((r.get(f"noise-{x:g}mm") or {}).get("AR_noicp")) for x in sig]
            brows.append([str(o), *ars, fmt_score((r.get("network") or {}).get("AR_noicp")),
                          _num(b.get("network_sigma_same_mae_mm"), ".1f")])
        s.add("Error budget: AR without ICP of the training targets with Gaussian radial noise of each sigma, "
              "beside the network's, and the sigma whose mean error equals the network's radial MAE.")
        s.add(Table(["object", "oracle", *[f"σ {x:g} mm" for x in sig], "network", "network ≈ σ (mm)"], brows))
        plot = runs.error_budget_plot_path(runs.diagnosis_dir(run.run_dir))
        if plot.is_file():
            s.add(Image("error_budget.png", plot.read_bytes(), "AR without ICP vs radial noise"))
    return s


def _pick(items: list, k: int) -> list:
    """``k`` items evenly spread over ``items`` (all of them when there are at most ``k``)."""
    if len(items) <= k:
        return list(items)
    return [items[int(i)] for i in np.unique(np.linspace(0, len(items) - 1, k).round().astype(int))]


def _section_overlays(run: R.Run) -> Section:
    s = Section("Pose overlays")
    files = R.overlay_files(run)
    if not files:
        return s.add(not_available(f"no overlays/*.png in {run.run_dir}"))
    from dltpose.infer.outputs import overlay_key        # the overlays' colours, where they are drawn

    s.add(f"{min(len(files), MAX_OVERLAYS)} of {len(files)} image(s) at full resolution; {overlay_key()}.")
    return s.add(*[Image(f"overlay_{f.name}", f.read_bytes(), f"overlay {f.stem}", full_size=True)
                   for f in _pick(files, MAX_OVERLAYS)])


def _section_frames(run: R.Run, tmp: Path) -> Section:
    from datagen.preview import preview

    s = Section("Generated training data")
    datasets = R.generated_datasets(run)
    if not datasets:
        return s.add(not_available(f"no data/*/train_pbr in {run.train_dir}"))
    for data in datasets:
        split = data / "train_pbr"
        frames, n_scenes = R.frames_with_gt(split)
        if not frames:
            s.add(not_available(f"{data.name}: no frame with an RGB image and a ground-truth EXR in {split}"))
            continue
        s.add(f"{data.name}: {len(frames)} frame(s) in {n_scenes} scene(s); panels: RGB, depth, instances, "
              "the first radial channel and the NOCS map.")
        for sid, im in _pick(frames, MAX_FRAMES):
            out = preview(data, "train_pbr", sid, im, tmp / f"frame_{data.name}_{sid}_{im}.png")
            s.add(Image(f"frame_{slug(data.name)}_{sid:06d}_{im:06d}.png", out.read_bytes(),
                        f"{data.name} train_pbr scene {sid} frame {im}"))
    return s


def _section_stages(run: R.Run) -> Section:
    s = Section("Stages")
    files = R.stage_files(run.run_dir)
    if not files:
        return s.add(not_available(f"no stages/*.json in {run.run_dir}"))
    rows, total = [], 0.0
    for f in files:
        try:
            st = R.load_json(f)
        except Exception as exc:
            rows.append([f.stem, not_available(R.reason(exc)), "", "", ""])
            continue
        sec = st.get("seconds")
        total += float(sec) if sec is not None else 0.0
        outs = st.get("outputs") or {}
        outs_txt = ", ".join(f"{k}: {v}" for k, v in sorted(outs.items())) if isinstance(outs, dict) else str(outs)
        rows.append([str(st.get("name", f.stem)), str(st.get("status", NOT_RECORDED)),
                     f"{float(sec):.1f}" if sec is not None else NOT_RECORDED,
                     str(st.get("input_hash") or "")[:12], outs_txt])
    rows.append(["total", "", f"{total:.1f}", "", fmt_seconds(total)])
    return s.add(Table(["stage", "status", "seconds", "input hash", "outputs"], rows))


def _section_config(run: R.Run) -> Section:
    s = Section("Configuration")
    if run.config is None:
        return s.add(not_available(run.config_error or "no config"))
    return s.add(("code", R.config_path(run.run_dir).read_text(encoding="utf-8"), "yaml"))


def _section_log(run: R.Run) -> Section:
    s = Section("Pipeline log")
    p = R.log_path(run)
    if not p.is_file():
        return s.add(not_available(f"no {p.name} in {run.run_dir}"))
    lines = p.read_text(encoding="utf-8", errors="replace").splitlines()
    tail = lines[-LOG_TAIL_LINES:]
    return s.add(("details", f"last {len(tail)} of {len(lines)} lines of {p.name}", "\n".join(tail)))


def _guarded(title: str, build: Callable[[], Section]) -> Section:
    """``build()``, or a section saying why it could not be built (a broken artefact must not
    cost the whole report)."""
    try:
        return build()
    except Exception as exc:
        return Section(title, [not_available(R.reason(exc))])


def build_sections(run_dir: Path, eval_dir: Path | None = None, train_dir: Path | None = None) -> list[Section]:
    """The report's sections, in order (see :mod:`pipelines.report`)."""
    run = R.read_run(Path(run_dir), eval_dir, train_dir)
    with tempfile.TemporaryDirectory(prefix="dltpose-report-") as t:
        tmp = Path(t)
        return [
            _guarded("Summary", lambda: _section_headline(run)),
            _guarded("Pose accuracy (BOP'19)", lambda: _section_scores(run)),
            _guarded("Recall vs threshold (Fig. 6)", lambda: _section_recall(run)),
            _guarded("Surface-point accuracy (Fig. 5)", lambda: _section_surface(run, tmp)),
            _guarded("Training", lambda: _section_training(run)),
            _guarded("Diagnosis: the network beside baselines", lambda: _section_diagnosis(run)),
            _guarded("Pose overlays", lambda: _section_overlays(run)),
            _guarded("Generated training data", lambda: _section_frames(run, tmp)),
            _guarded("Stages", lambda: _section_stages(run)),
            _guarded("Configuration", lambda: _section_config(run)),
            _guarded("Pipeline log", lambda: _section_log(run)),
        ]
