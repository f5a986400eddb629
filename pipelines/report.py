"""A run's report: one self-contained HTML page and its Markdown twin.

    python -m pipelines.report --run RUN_DIR [--eval DIR] [--train-run DIR] [--title TEXT]

Reads what the pipeline left in RUN_DIR and draws it; it computes nothing of its own beyond
gathering numbers into tables and plots (the surface-error statistics come from
:mod:`dltpose.analysis`, the frame pictures from :mod:`datagen.preview`):

=========================  ==================================================================
``config.yaml``            the resolved settings (shown as a code block)
``stages/*.json``          per stage {"name", "status", "seconds", "input_hash", "outputs"}
``models/NAME/model.json`` the trained networks; ``last.pt``'s ``history`` gives the curves
``eval/scores.json``       ``python -m dltpose.eval`` with ICP; ``eval_noicp/`` without
``points/*.npz``           ``python -m dltpose.infer --points`` (the paper's Fig. 5)
``overlays/*.png``         ``python -m dltpose.infer --overlays``
``data/DATASET/train_pbr`` the generated training frames (BOP layout)
``pipeline.log``           the last lines, in a collapsible section
=========================  ==================================================================

``--train-run DIR`` (``train_dir``) reads ``models/`` and ``data/`` from another run folder: the
training run, for reports of an evaluation folder (``pipelines.evaluate_bop``) that holds only the
inference and scores. Every part may be missing: its section then says ``not available: <reason>``. The published
numbers of the paper come from ``assets/pipelines/paper_results.yaml``; a null there is printed
as ``not recorded``.

Outputs: ``RUN_DIR/report.html`` (images embedded as base64 PNG, inline CSS) and
``RUN_DIR/report.md`` (images as files in ``RUN_DIR/report_files/``, linked relatively), each
written atomically. The same inputs give the same bytes: nothing time-dependent is printed and
the PNGs carry no software or date metadata.
"""
from __future__ import annotations

import argparse
import base64
import html
import io
import math
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dltpose.bop.fileio import write_bytes_atomic, write_text_atomic
from dltpose.cli import run_cli
from dltpose.errors import DltposeError

PAPER_RESULTS = Path(__file__).resolve().parent.parent / "assets" / "pipelines" / "paper_results.yaml"
REPORT_HTML = "report.html"
REPORT_MD = "report.md"
REPORT_FILES = "report_files"
LOG_TAIL_LINES = 30
MAX_OVERLAYS = 4
MAX_FRAMES = 3
NOT_RECORDED = "not recorded"

# (column title, key in scores.json), the order of dltpose.eval's own table.
SCORE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("AR", "AR"), ("AR_VSD", "AR_VSD"), ("AR_MSSD", "AR_MSSD"), ("AR_MSPD", "AR_MSPD"),
    ("ADD(-S)", "ADD(-S)"), ("AUC ADD-S", "AUC_ADD-S"), ("AUC ADD(-S)", "AUC_ADD(-S)"))


def fmt_score(x: Any) -> str:
    """A score in [0, 1] as the report prints it: 3 decimals (``0.734``); None/NaN -> ``not recorded``."""
    if x is None:
        return NOT_RECORDED
    x = float(x)
    return NOT_RECORDED if math.isnan(x) else f"{x:.3f}"


def fmt_seconds(s: float) -> str:
    """``12.3 s``, ``4 min 05 s``, ``2 h 03 min 04 s``."""
    s = float(s)
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min {sec:02d} s"


# --------------------------------------------------------------------------------------------
# Document model: sections of blocks, rendered twice (HTML and Markdown).

@dataclass
class Image:
    """A PNG (bytes) with a file name (used by the Markdown twin) and a caption."""
    name: str
    png: bytes
    caption: str


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""


@dataclass
class Section:
    """A titled list of blocks: str (a paragraph), Table, Image, ("code", text[, language]) or
    ("details", summary, text)."""
    title: str
    blocks: list[Any] = field(default_factory=list)

    def add(self, *blocks: Any) -> "Section":
        self.blocks.extend(blocks)
        return self


_NUMBER = re.compile(r"^[-+]?[0-9][0-9,]*(\.[0-9]+)?$")


def numeric_columns(table: Table) -> list[bool]:
    """Per column: True when every cell that is not empty or a "not ..." note is a number (such
    columns are right-aligned); the first column is the row label and always left-aligned."""
    out = []
    for j in range(len(table.header)):
        cells = [r[j] for r in table.rows if j < len(r) and r[j] and not r[j].startswith("not ")]
        out.append(j > 0 and bool(cells) and all(_NUMBER.match(c) for c in cells))
    return out


def not_available(reason: str) -> str:
    return f"not available: {reason}"


_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #ccc;padding-bottom:.2em}h2{border-bottom:1px solid #ddd;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0 1.2em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left}th{background:#f2f2f2}
.num{text-align:right}caption{caption-side:top;text-align:left;font-weight:bold;
padding:.2em 0}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}
pre{background:#f7f7f7;border:1px solid #ddd;padding:.6em;overflow-x:auto;font-size:.85em}
.na{color:#a33;font-style:italic}details summary{cursor:pointer;font-weight:bold}
"""


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def render_html(title: str, sections: Sequence[Section]) -> str:
    """The self-contained HTML page (inline CSS, images as data: URIs)."""
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f"<title>{e(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>", f"<h1>{e(title)}</h1>"]
    out.append("<nav><ul>" + "".join(f'<li><a href="#{_slug(s.title)}">{e(s.title)}</a></li>' for s in sections)
               + "</ul></nav>")
    for s in sections:
        out.append(f'<h2 id="{_slug(s.title)}">{e(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, str):
                cls = ' class="na"' if b.startswith("not available:") else ""
                out.append(f"<p{cls}>{e(b)}</p>")
            elif isinstance(b, Table):
                rows = ["<table>"]
                if b.caption:
                    rows.append(f"<caption>{e(b.caption)}</caption>")
                num = [' class="num"' if n else "" for n in numeric_columns(b)]
                rows.append("<thead><tr>" + "".join(f"<th{a}>{e(h)}</th>" for h, a in zip(b.header, num))
                            + "</tr></thead><tbody>")
                rows += ["<tr>" + "".join(f"<td{a}>{e(c)}</td>" for c, a in zip(r, num)) + "</tr>" for r in b.rows]
                rows.append("</tbody></table>")
                out.append("\n".join(rows))
            elif isinstance(b, Image):
                data = base64.b64encode(b.png).decode("ascii")
                out.append(f'<figure><img alt="{e(b.caption)}" src="data:image/png;base64,{data}">'
                           f"<figcaption>{e(b.caption)}</figcaption></figure>")
            elif b[0] == "code":
                out.append(f"<pre><code>{e(b[1])}</code></pre>")
            elif b[0] == "details":
                out.append(f"<details><summary>{e(b[1])}</summary><pre><code>{e(b[2])}</code></pre></details>")
            else:
                raise TypeError(f"unknown block {b!r}")
    out += ["</body>", "</html>", ""]
    return "\n".join(out)


def _md_cell(text: str) -> str:
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _fence(text: str) -> str:
    """A code fence longer than any run of backticks in ``text``."""
    longest = max((len(m) for m in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def render_markdown(title: str, sections: Sequence[Section], files_dir: str = REPORT_FILES) -> str:
    """The Markdown twin; images are linked as ``files_dir/NAME`` (written by the caller)."""
    out = [f"# {title}", ""]
    for s in sections:
        out += [f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, str):
                out += [f"*{b}*" if b.startswith("not available:") else b, ""]
            elif isinstance(b, Table):
                if b.caption:
                    out += [f"**{b.caption}**", ""]
                out.append("| " + " | ".join(_md_cell(h) for h in b.header) + " |")
                out.append("|" + "|".join("---:" if n else "---" for n in numeric_columns(b)) + "|")
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b.rows]
                out.append("")
            elif isinstance(b, Image):
                alt = b.caption.replace("[", "(").replace("]", ")")
                out += [f"![{alt}]({files_dir}/{b.name})", "", f"*{b.caption}*", ""]
            elif b[0] == "code":
                f = _fence(b[1])
                out += [f + (b[2] if len(b) > 2 else ""), b[1].rstrip("\n"), f, ""]
            elif b[0] == "details":
                f = _fence(b[2])
                out += ["<details>", f"<summary>{html.escape(b[1])}</summary>", "", f, b[2].rstrip("\n"), f, "",
                        "</details>", ""]
            else:
                raise TypeError(f"unknown block {b!r}")
    return "\n".join(out).rstrip("\n") + "\n"


# --------------------------------------------------------------------------------------------
# Plots (deterministic PNG bytes).

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> bytes:
    """The figure as PNG bytes without Software/date metadata, then closed."""
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def plot_training(name: str, history: Sequence[dict]) -> bytes:
    """Train and validation loss against epoch (log scale when every loss is positive)."""
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    ep = [int(h["epoch"]) for h in history]
    tr = [float(h["train_loss"]) if h.get("train_loss") is not None else np.nan for h in history]
    va = [float(h["val_loss"]) if h.get("val_loss") is not None else np.nan for h in history]
    with plt.rc_context({"svg.hashsalt": "dltpose-report"}):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        ax.plot(ep, tr, "o-", ms=3, label="train")
        ax.plot(ep, va, "s-", ms=3, label="validation")
        vals = np.array([v for v in tr + va if np.isfinite(v)])
        if vals.size and (vals > 0).all():
            ax.set_yscale("log")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set(xlabel="epoch", ylabel="loss", title=f"{name}: training curves")
        ax.grid(alpha=0.3)
        ax.legend()
        return _png(fig)


def recall_curves(scores: dict) -> dict[str, tuple[list[float], list[float]]]:
    """{"MSSD": (thresholds as fraction of diameter, recall), "MSPD": (px, recall), "VSD":
    (thresholds, recall averaged over tau)} from a scores.json's ``recalls`` and ``thresholds``."""
    from dltpose.eval.scoring import MSPD_THS, MSSD_THS, VSD_THS

    r, th = scores["recalls"], scores.get("thresholds", {})
    vsd = np.asarray(r["vsd"], dtype=np.float64)           # [tau][th]
    return {"MSSD": ([float(x) for x in th.get("mssd_fraction_of_diameter", MSSD_THS)], [float(x) for x in r["mssd"]]),
            "MSPD": ([float(x) for x in th.get("mspd_px_at_width_640", MSPD_THS)], [float(x) for x in r["mspd"]]),
            "VSD": ([float(x) for x in th.get("vsd", VSD_THS)], [float(x) for x in vsd.mean(axis=0)])}


def plot_recall_sweep(curves: dict[str, dict[str, tuple[list[float], list[float]]]]) -> bytes:
    """The paper's Fig. 6: recall vs threshold for MSSD, MSPD and VSD, one curve per setting
    (``curves``: {setting label: :func:`recall_curves`})."""
    plt = _pyplot()
    xlabels = {"MSSD": "MSSD threshold (fraction of diameter)", "MSPD": "MSPD threshold (px at width 640)",
               "VSD": "VSD threshold (recall averaged over tau)"}
    with plt.rc_context({"svg.hashsalt": "dltpose-report"}):
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        for ax, metric in zip(axes, ("MSSD", "MSPD", "VSD")):
            for (label, c), marker in zip(curves.items(), ("o-", "s--", "^:")):
                x, y = c[metric]
                ax.plot(x, y, marker, ms=4, label=label)
            ax.set(xlabel=xlabels[metric], ylabel="recall", title=f"{metric} recall", ylim=(-0.02, 1.02))
            ax.grid(alpha=0.3)
            ax.legend()
        return _png(fig)


# --------------------------------------------------------------------------------------------
# Reading the run.

def _load_yaml(path: Path) -> Any:
    import yaml
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _load_json(path: Path) -> Any:
    from dltpose.bop.fileio import load_json
    return load_json(path)


def _find_key(cfg: Any, *names: str) -> tuple[bool, Any]:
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


@dataclass
class _Run:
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


def _eval_dirs(run_dir: Path, eval_dir: Path | None) -> tuple[Path, Path]:
    """(folder of the ICP scores.json, folder of the no-ICP one). ``eval_dir`` may be the ICP
    folder itself (holding scores.json; no-ICP in the sibling ``<name>_noicp``) or a folder
    holding ``eval/`` and ``eval_noicp/``; None means RUN_DIR holds them."""
    base = run_dir if eval_dir is None else Path(eval_dir)
    if eval_dir is not None and (base / "scores.json").is_file():
        return base, base.with_name(base.name + "_noicp")
    return base / "eval", base / "eval_noicp"


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if not isinstance(exc, DltposeError) else str(exc)


def _read_run(run_dir: Path, eval_dir: Path | None, train_dir: Path | None = None) -> _Run:
    icp, noicp = _eval_dirs(run_dir, eval_dir)
    run = _Run(run_dir, icp, noicp, Path(train_dir) if train_dir is not None else run_dir)
    cfg_path = run_dir / "config.yaml"
    if cfg_path.is_file():
        try:
            c = _load_yaml(cfg_path)
            run.config = c if isinstance(c, dict) else {"value": c}
        except Exception as exc:  # a broken file is reported, not fatal
            run.config_error = _reason(exc)
    else:
        run.config_error = f"no {cfg_path.name} in {run_dir}"
    for key, d in (("icp", icp), ("noicp", noicp)):
        p = d / "scores.json"
        if not p.is_file():
            run.scores[key], run.score_errors[key] = None, f"no {p}"
            continue
        try:
            s = _load_json(p)
            if not isinstance(s, dict) or "AR" not in s:
                raise ValueError(f"{p} holds no 'AR' score")
            run.scores[key] = s
        except Exception as exc:
            run.scores[key], run.score_errors[key] = None, _reason(exc)
    try:
        p = _load_yaml(PAPER_RESULTS)
        run.paper = p if isinstance(p, dict) else {}
    except Exception as exc:
        run.paper_error = _reason(exc)
    return run


def _dataset(run: _Run) -> str | None:
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        if s and isinstance(s.get("meta"), dict) and s["meta"].get("dataset"):
            return str(s["meta"]["dataset"])
    found, v = _find_key(run.config, "dataset")
    if found and isinstance(v, str):
        return v
    data = sorted(p.name for p in (run.train_dir / "data").glob("*") if (p / "train_pbr").is_dir())
    return data[0] if data else None


def _split(run: _Run) -> str | None:
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        if s and isinstance(s.get("meta"), dict) and s["meta"].get("split"):
            return str(s["meta"]["split"])
    found, v = _find_key(run.config, "split", "test_split", "eval_split")
    return str(v) if found and v is not None else None


def _data_source(run: _Run) -> str:
    found, bop = _find_key(run.config, "bop_path", "bop_root")
    if found and bop:
        return f"BOP root {bop}"
    if found:
        return "built-in stand-in models (no BOP root)"
    for s in (run.scores.get("icp"), run.scores.get("noicp")):
        m = s.get("meta") if s else None
        if isinstance(m, dict) and m.get("models"):
            return f"models from {m['models']}"
    return NOT_RECORDED


def _stages(run_dir: Path) -> list[dict]:
    return [_load_json(p) for p in sorted((run_dir / "stages").glob("*.json"))]


# --------------------------------------------------------------------------------------------
# Sections.

def _section_headline(run: _Run) -> Section:
    s = Section("Summary")
    ds = _dataset(run)
    total = NOT_RECORDED
    try:
        st = _stages(run.run_dir)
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
            ["split", _split(run) or NOT_RECORDED],
            ["data from", _data_source(run)],
            ["total time", total],
            ["run folder", run.run_dir.name]]
    if ds and isinstance(run.paper.get(ds), dict):
        rows.insert(2, ["AR in the paper", fmt_score(run.paper[ds].get("AR"))])
    return s.add(Table(["", "value"], rows))


def _score_row(label: str, s: dict) -> list[str]:
    return [label] + [fmt_score(s.get(k)) for _, k in SCORE_COLUMNS] + [str(int(s.get("n_targets", 0)))]


def _section_scores(run: _Run) -> Section:
    s = Section("Pose accuracy (BOP'19)")
    ds = _dataset(run)
    paper = run.paper.get(ds) if ds else None
    if run.paper_error:
        s.add(not_available(f"paper numbers: {run.paper_error}"))
        paper = {}
    elif not isinstance(paper, dict):
        s.add(f"Paper numbers for {ds or 'this dataset'}: {NOT_RECORDED} (no entry in {PAPER_RESULTS.name}).")
        paper = {}
    else:
        s.add(f"Paper numbers: {paper.get('source') or NOT_RECORDED}"
              + (f"; setting: {paper['setting']}" if paper.get("setting") else "") + ".")
    s.add("Scores are fractions in [0, 1] (3 decimals); the 'all' row pools every target instance.")
    icp, noicp = run.scores.get("icp"), run.scores.get("noicp")
    s.add(Table(["metric", "with ICP", "without ICP", "paper"],
                [[title, fmt_score(icp.get(k)) if icp else "not available",
                  fmt_score(noicp.get(k)) if noicp else "not available", fmt_score(paper.get(k))]
                 for title, k in SCORE_COLUMNS]
                + [["targets", str(int(icp.get("n_targets", 0))) if icp else "not available",
                    str(int(noicp.get("n_targets", 0))) if noicp else "not available", ""]],
                caption="Dataset level"))
    paper_obj = paper.get("per_object") or {}
    for key, label in (("icp", "with ICP"), ("noicp", "without ICP")):
        sc = run.scores.get(key)
        if sc is None:
            s.add(not_available(f"scores {label}: {run.score_errors[key]}"))
            continue
        per = sc.get("per_object") or {}
        rows = []
        for obj in sorted(per, key=lambda o: int(o)):
            po = paper_obj.get(int(obj), paper_obj.get(str(obj))) or {}
            rows.append(_score_row(str(obj), per[obj]) + [fmt_score(po.get("AR"))])
        rows.append(_score_row("all", sc) + [fmt_score(paper.get("AR"))])
        s.add(Table(["obj"] + [t for t, _ in SCORE_COLUMNS] + ["targets", "paper AR"], rows,
                    caption=f"Per object, {label}"))
    return s


def _section_recall(run: _Run) -> Section:
    s = Section("Recall vs threshold (Fig. 6)")
    curves = {}
    for key, label in (("icp", "with ICP"), ("noicp", "without ICP")):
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


def _section_surface(run: _Run, tmp: Path) -> Section:
    from dltpose.analysis import PERCENTILES, percentile_table, plot_surface_error, surface_errors

    s = Section("Surface-point accuracy (Fig. 5)")
    files = sorted((run.run_dir / "points").glob("*.npz"))
    if not files:
        return s.add(not_available(f"no points/*.npz in {run.run_dir}"))
    errs: dict[int, list[np.ndarray]] = {}
    n_inst: dict[int, int] = {}
    no_gt = 0
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            obj = int(np.asarray(z["obj_id"]).reshape(-1)[0])
            if "true_obj_pts_mm" not in z.files:
                no_gt += 1
                continue
            errs.setdefault(obj, []).append(surface_errors(z["obj_pts_mm"], z["true_obj_pts_mm"]))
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


def _section_training(run: _Run) -> Section:
    s = Section("Training")
    dirs = sorted(p.parent for p in (run.train_dir / "models").glob("*/model.json"))
    if not dirs:
        return s.add(not_available(f"no models/*/model.json in {run.train_dir}"))
    rows, blocks = [], []
    for d in dirs:
        try:
            m = _load_json(d / "model.json")
        except Exception as exc:
            blocks.append(not_available(f"{d.name}: {_reason(exc)}"))
            continue
        net = m.get("network") or {}
        params = m.get("parameters")
        name = str(m.get("name", d.name))
        history, why = None, None
        ck = d / "last.pt"
        if ck.is_file():
            try:
                import torch
                history = list(torch.load(ck, map_location="cpu", weights_only=True).get("history") or [])
            except Exception as exc:
                why = _reason(exc)
        else:
            why = f"no {ck.name} in {d}"
        vals = [float(h["val_loss"]) for h in history or [] if h.get("val_loss") is not None]
        secs = [float(h["seconds"]) for h in history or [] if h.get("seconds") is not None]
        rows.append([name, str(m.get("dataset", NOT_RECORDED)), ", ".join(str(o) for o in m.get("obj_ids", [])),
                     str(net.get("backbone", NOT_RECORDED)), str(net.get("n_keypoints", NOT_RECORDED)),
                     str(m.get("crop_size", NOT_RECORDED)),
                     f"{int(params):,}" if isinstance(params, (int, float)) else NOT_RECORDED,
                     str(len(history)) if history is not None else "not available",
                     f"{min(vals):.4f}" if vals else "not available",
                     fmt_seconds(sum(secs)) if secs else "not available"])
        if history:
            blocks.append(Image(f"training_{_slug(name) or 'model'}.png", plot_training(name, history),
                                f"{name}: train and validation loss per epoch"))
        else:
            blocks.append(not_available(f"training curves of {name}: {why or 'empty history in last.pt'}"))
    s.add(Table(["model", "dataset", "objects", "backbone", "keypoints", "crop", "parameters", "epochs",
                 "best val loss", "train time"], rows))
    return s.add(*blocks)


def _pick(items: list, k: int) -> list:
    """``k`` items evenly spread over ``items`` (all of them when there are at most ``k``)."""
    if len(items) <= k:
        return list(items)
    return [items[int(i)] for i in np.unique(np.linspace(0, len(items) - 1, k).round().astype(int))]


def _section_overlays(run: _Run) -> Section:
    s = Section("Pose overlays")
    files = sorted((run.run_dir / "overlays").glob("*.png"))
    if not files:
        return s.add(not_available(f"no overlays/*.png in {run.run_dir}"))
    s.add(f"{min(len(files), MAX_OVERLAYS)} of {len(files)} image(s); blue: estimate, red: ground truth.")
    return s.add(*[Image(f"overlay_{f.name}", f.read_bytes(), f"overlay {f.stem}") for f in _pick(files, MAX_OVERLAYS)])


def _section_frames(run: _Run, tmp: Path) -> Section:
    from datagen.preview import preview
    from dltpose.bop import layout

    s = Section("Generated training data")
    datasets = sorted(p for p in (run.train_dir / "data").glob("*") if (p / "train_pbr").is_dir())
    if not datasets:
        return s.add(not_available(f"no data/*/train_pbr in {run.train_dir}"))
    for data in datasets:
        split = data / "train_pbr"
        frames = []
        for sid in layout.scene_ids(split):
            sd = layout.scene_dir(split, sid)
            frames += [(sid, int(p.stem)) for p in sorted((sd / "rgb").glob("*.png")) if p.stem.isdigit()
                       and layout.gt_exr_path(sd, int(p.stem)).is_file()]
        n_scenes = len(layout.scene_ids(split))
        if not frames:
            s.add(not_available(f"{data.name}: no frame with an RGB image and a ground-truth EXR in {split}"))
            continue
        s.add(f"{data.name}: {len(frames)} frame(s) in {n_scenes} scene(s); panels: RGB, depth, instances, "
              "the first radial channel and the NOCS map.")
        for sid, im in _pick(frames, MAX_FRAMES):
            out = preview(data, "train_pbr", sid, im, tmp / f"frame_{data.name}_{sid}_{im}.png")
            s.add(Image(f"frame_{_slug(data.name)}_{sid:06d}_{im:06d}.png", out.read_bytes(),
                        f"{data.name} train_pbr scene {sid} frame {im}"))
    return s


def _section_stages(run: _Run) -> Section:
    s = Section("Stages")
    files = sorted((run.run_dir / "stages").glob("*.json"))
    if not files:
        return s.add(not_available(f"no stages/*.json in {run.run_dir}"))
    rows, total = [], 0.0
    for f in files:
        try:
            st = _load_json(f)
        except Exception as exc:
            rows.append([f.stem, not_available(_reason(exc)), "", "", ""])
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


def _section_config(run: _Run) -> Section:
    s = Section("Configuration")
    if run.config is None:
        return s.add(not_available(run.config_error or "no config"))
    return s.add(("code", (run.run_dir / "config.yaml").read_text(encoding="utf-8"), "yaml"))


def _section_log(run: _Run) -> Section:
    s = Section("Pipeline log")
    p = run.run_dir / "pipeline.log"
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
        return Section(title, [not_available(_reason(exc))])


def build_sections(run_dir: Path, eval_dir: Path | None = None, train_dir: Path | None = None) -> list[Section]:
    """The report's sections, in order (see the module docstring)."""
    run = _read_run(Path(run_dir), eval_dir, train_dir)
    with tempfile.TemporaryDirectory(prefix="dltpose-report-") as t:
        tmp = Path(t)
        return [
            _guarded("Summary", lambda: _section_headline(run)),
            _guarded("Pose accuracy (BOP'19)", lambda: _section_scores(run)),
            _guarded("Recall vs threshold (Fig. 6)", lambda: _section_recall(run)),
            _guarded("Surface-point accuracy (Fig. 5)", lambda: _section_surface(run, tmp)),
            _guarded("Training", lambda: _section_training(run)),
            _guarded("Pose overlays", lambda: _section_overlays(run)),
            _guarded("Generated training data", lambda: _section_frames(run, tmp)),
            _guarded("Stages", lambda: _section_stages(run)),
            _guarded("Configuration", lambda: _section_config(run)),
            _guarded("Pipeline log", lambda: _section_log(run)),
        ]


def write_report(run_dir: Path, eval_dir: Path | None = None, title: str | None = None,
                 train_dir: Path | None = None) -> tuple[Path, Path]:
    """Write ``RUN_DIR/report.html`` and ``RUN_DIR/report.md`` (plus ``RUN_DIR/report_files/*.png``
    for the Markdown) and return their paths (html, md).

    ``eval_dir``: where the scores are, when not in RUN_DIR/eval and RUN_DIR/eval_noicp (see
    :func:`_eval_dirs`). ``title``: the page title (default ``DLTPose run report: NAME``).
    ``train_dir``: the run folder holding ``models/`` and ``data/`` (default ``run_dir``).
    Missing or broken parts of the run become ``not available: <reason>`` lines. Raises
    :class:`DltposeError` when ``run_dir`` is not a folder."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DltposeError(f"run folder {run_dir} not found")
    title = title or f"DLTPose run report: {run_dir.resolve().name}"
    sections = build_sections(run_dir, eval_dir, train_dir)
    images = [b for s in sections for b in s.blocks if isinstance(b, Image)]
    files = run_dir / REPORT_FILES
    names: set[str] = set()
    for im in images:                      # two models whose names slug alike: number the second
        stem, k = im.name[:-len(".png")], 1
        while im.name in names:
            k += 1
            im.name = f"{stem}_{k}.png"
        names.add(im.name)
    for im in images:
        write_bytes_atomic(files / im.name, im.png)
    if files.is_dir():
        for old in sorted(files.glob("*.png")):
            if old.name not in names:
                old.unlink()
    md, page = run_dir / REPORT_MD, run_dir / REPORT_HTML
    write_text_atomic(md, render_markdown(title, sections))
    write_text_atomic(page, render_html(title, sections))
    return page, md


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, type=Path, help="the pipeline's RUN_DIR")
    ap.add_argument("--eval", type=Path, help="folder of the scores (default: RUN_DIR/eval and RUN_DIR/eval_noicp)")
    ap.add_argument("--train-run", type=Path, help="run folder with models/ and data/ (default: RUN_DIR)")
    ap.add_argument("--title")
    args = ap.parse_args(argv)
    page, md = write_report(args.run, args.eval, args.title, train_dir=args.train_run)
    print(f"wrote {page} and {md}")
    return 0


if __name__ == "__main__":
    run_cli(main)
