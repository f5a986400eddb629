"""Writing a run's report: ``report.html``, ``report.md`` and the Markdown's images."""
from __future__ import annotations

from pathlib import Path

from dltpose.bop.fileio import write_bytes_atomic, write_text_atomic
from dltpose.errors import DltposeError
from pipelines.report.document import REPORT_FILES, REPORT_HTML, REPORT_MD, Image, render_html, render_markdown
from pipelines.report.sections import build_sections


def write_report(run_dir: Path, eval_dir: Path | None = None, title: str | None = None,
                 train_dir: Path | None = None) -> tuple[Path, Path]:
    """Write ``RUN_DIR/report.html`` and ``RUN_DIR/report.md`` (plus ``RUN_DIR/report_files/*.png``
    for the Markdown) and return their paths (html, md).

    ``eval_dir``: where the scores are, when not in RUN_DIR/eval and RUN_DIR/eval_noicp (see
    :func:`pipelines.report.run.eval_dirs`). ``title``: the page title (default ``DLTPose run
    report: NAME``). ``train_dir``: the run folder holding ``models/`` and ``data/`` (default
    ``run_dir``). Missing or broken parts of the run become ``not available: <reason>`` lines.
    Raises :class:`DltposeError` when ``run_dir`` is not a folder."""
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
