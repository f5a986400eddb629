"""Evaluate pose estimates the way the BOP benchmark does (BOP'19: AR of VSD, MSSD, MSPD), plus
ADD(-S) and the YCB-V AUCs.

    python -m dltpose.eval --results FILE.csv [--bop-path ROOT] [--dataset NAME] [--split test]
        [--targets FILE] [--out DIR] [--workers K] [--json] [--allow-missing] [--no-models-eval]

FILE.csv is a BOP'19 results file (``scene_id,im_id,obj_id,score,R,t,time``; checked as BOP's
submission checker does). ROOT/NAME/SPLIT is a BOP-layout split: a real BOP test set unzipped
into ROOT, or a folder written by ``python -m datagen.render --out ROOT``. NAME and SPLIT default
to the ones in the file name METHOD_NAME-SPLIT.csv (else --dataset is required and SPLIT is
``test``); ROOT to $BOP_PATH. Targets come from --targets, else ROOT/NAME/test_targets_bop19.json
(or test_targets_bop24.json, whose images have every annotated object as a target) for a test
split, else every object instance with visib_fract >= 0.1. The pose errors use ROOT/NAME/models_eval
(BOP's uniformly resampled models); a dataset without it gets one made beside its models, once
(``--no-models-eval``: score on the rendering models, said in one line).

Writes DIR/scores.json (default: FILE's folder / FILE's stem + "_eval") and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Sequence

from dltpose.bop.fileio import save_json
from dltpose.bop.layout import BOP_PATH_ENV, bop_root
from dltpose.bop.results import parse_results_filename
from dltpose.cli import check_output_dir, note, run_cli
from dltpose.errors import BopFormatError, DatasetNotFoundError


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", type=Path, required=True, help="BOP'19 results CSV (METHOD_DATASET-SPLIT.csv)")
    ap.add_argument("--bop-path", help=f"root holding DATASET/SPLIT (default: ${BOP_PATH_ENV})")
    ap.add_argument("--dataset", help="dataset folder name under the root (default: from the file name)")
    ap.add_argument("--split", help="split folder (default: from the file name, else test)")
    ap.add_argument("--targets", type=Path, help="test_targets_bop19.json-style targets (default: see above)")
    ap.add_argument("--out", type=Path, help="output folder for scores.json (default: beside the CSV)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--json", action="store_true", help="print scores.json instead of the table")
    ap.add_argument("--allow-missing", action="store_true",
                    help="drop estimates naming scenes, images or objects the split does not have, with a warning "
                         "that counts them (default: an error)")
    ap.add_argument("--no-models-eval", action="store_true",
                    help="for a dataset without models_eval/, score on the rendering models instead of making "
                         "uniformly remeshed evaluation models beside them (BOP scores on those)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers must be >= 1")

    dataset, split = args.dataset, args.split
    try:
        _, name_dataset, name_split = parse_results_filename(args.results)
    except BopFormatError:
        if dataset is None:
            raise BopFormatError(args.results, None, "cannot tell the dataset: name the file METHOD_DATASET-SPLIT.csv "
                                                     "or pass --dataset") from None
        name_dataset, name_split = None, None
    dataset = dataset or name_dataset
    split = split or name_split or "test"
    out = check_output_dir(args.out or args.results.parent / (args.results.stem + "_eval"))
    root = bop_root(args.bop_path)
    if root is None:
        raise DatasetNotFoundError(f"no BOP root: pass --bop-path ROOT (or set {BOP_PATH_ENV}) with ROOT/{dataset}/{split}/; "
                                   f"for a real BOP test set download {dataset}_base.zip, {dataset}_models.zip and "
                                   f"{dataset}_test_bop19.zip from https://bop.felk.cvut.cz/datasets/ and unzip them into ROOT")
    dataset_dir = root / dataset
    if not dataset_dir.is_dir():
        raise DatasetNotFoundError(f"{dataset_dir} not found (BOP root {root}, dataset {dataset!r})")

    from dltpose.eval.evaluate import evaluate
    from dltpose.eval.scoring import format_table

    ev = evaluate(args.results, dataset_dir, split, targets_path=args.targets, workers=args.workers,
                  allow_missing=args.allow_missing, make_models_eval=not args.no_models_eval)
    doc = {"meta": ev.meta, **ev.scores, "timings_s": ev.timings_s}
    save_json(out / "scores.json", doc)
    if args.json:
        print(json.dumps(doc, indent=1, sort_keys=True, default=float))
    else:
        m = ev.meta
        print(f"{m['dataset']} {m['split']}: {m['n_images']} images, {m['n_estimates_evaluated']} of "
              f"{m['n_estimates_in_file']} estimates evaluated (targets: {os.path.basename(m['targets'])})")
        print(format_table(ev.scores))
        t = m["average_time_per_image_s"]
        print(f"AR {ev.scores['AR']:.4f}; average time per image {t:.3f} s" if t >= 0 else
              f"AR {ev.scores['AR']:.4f}; no time per image in the results")
    note(f"wrote {out / 'scores.json'} in {ev.meta['eval_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    run_cli(main)
