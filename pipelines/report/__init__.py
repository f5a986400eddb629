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

Modules: :mod:`~pipelines.report.run` reads the run folder (every path the report reads),
:mod:`~pipelines.report.sections` builds each section from it, :mod:`~pipelines.report.plots`
draws the plots, :mod:`~pipelines.report.document` is the document model and its HTML and
Markdown rendering, :mod:`~pipelines.report.write` writes the files, :mod:`~pipelines.report.cli`
is the command.
"""
from pipelines.report.cli import main
from pipelines.report.document import (NOT_RECORDED, REPORT_FILES, REPORT_HTML, REPORT_MD, Image, Section, Table,
                                       fmt_score, fmt_seconds, not_available, numeric_columns, render_html,
                                       render_markdown)
from pipelines.report.plots import plot_recall_sweep, plot_training, recall_curves
from pipelines.report.run import PAPER_RESULTS
from pipelines.report.sections import LOG_TAIL_LINES, MAX_FRAMES, MAX_OVERLAYS, SCORE_COLUMNS, build_sections
from pipelines.report.write import write_report

__all__ = ["LOG_TAIL_LINES", "MAX_FRAMES", "MAX_OVERLAYS", "NOT_RECORDED", "PAPER_RESULTS", "REPORT_FILES",
           "REPORT_HTML", "REPORT_MD", "SCORE_COLUMNS", "Image", "Section", "Table", "build_sections", "fmt_score",
           "fmt_seconds", "main", "not_available", "numeric_columns", "plot_recall_sweep", "plot_training",
           "recall_curves", "render_html", "render_markdown", "write_report"]
