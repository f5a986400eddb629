"""A run's report: one self-contained HTML page and its Markdown twin.

    python -m pipelines.report --run RUN_DIR [--eval DIR] [--train-run DIR] [--title TEXT]

See :mod:`pipelines.report` for what it reads and writes.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from pipelines.report.write import write_report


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

