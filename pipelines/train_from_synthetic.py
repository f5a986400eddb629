"""The main job: object models -> synthetic data -> trained networks -> BOP scores and a report,
in stages that skip what is done and resume what was interrupted.

    python -m pipelines.train_from_synthetic [--dataset icbin] [--preset tiny|small|cpu30|paper]
        [--config FILE] [--out RUN_DIR] [--from-stage NAME] [--nproc-per-node N] [KEY=VALUE ...]

Stages (see :mod:`pipelines.stages`): assets -> render_train -> render_test -> detector -> train
-> infer -> evaluate -> report. Each writes ``RUN_DIR/stages/NAME.json`` (status, input hash,
outputs, seconds); a rerun skips the stages whose inputs did not change, resumes an interrupted
one, and after a changed setting reruns only the stages that depend on it. ``--from-stage NAME``
reruns NAME and every later stage. ``RUN_DIR/config.yaml`` holds the resolved configuration;
rerunning with only ``--out RUN_DIR`` continues that configuration. ``RUN_DIR/pipeline.log``
gathers every command's output. Default RUN_DIR: ``runs/DATASET-PRESET``.

Configuration: the preset (``assets/pipelines/PRESET.yaml``, default ``tiny``), then
``--config FILE`` (the same keys, any subset), then ``KEY=VALUE`` overrides with dotted keys,
values as YAML scalars: ``train.epochs=3 render_train.scenes=4 infer.oracle_masks=false``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Mapping, Sequence

from dltpose.cli import check_output_dir, run_cli
from pipelines import config as C
from pipelines.engine.graph import lock_run_dir, run_stages
from pipelines.engine.runner import Console, RunLog, describe
from pipelines.stages import STAGE_NAMES, STAGES


def read_ar(path: Path) -> float | None:
    """The AR of a ``scores.json``, or None when the file is missing or holds none."""
    try:
        ar = json.loads(Path(path).read_text(encoding="utf-8")).get("AR")
    except (OSError, ValueError, AttributeError):
        return None
    return float(ar) if isinstance(ar, (int, float)) else None


def summary_line(run_dir: Path, records: Mapping[str, dict]) -> str:
    """``AR 0.512 (without ICP 0.431); report: RUN_DIR/report.html`` from the run's outputs."""
    outs = (records.get("evaluate") or {}).get("outputs") or {}
    ar = read_ar(run_dir / outs["scores"]) if "scores" in outs else None
    ar0 = read_ar(run_dir / outs["scores_noicp"]) if "scores_noicp" in outs else None
    html = ((records.get("report") or {}).get("outputs") or {}).get("html")
    text = f"AR {ar:.3f}" if ar is not None else "AR not available"
    text += f" (without ICP {ar0:.3f})" if ar0 is not None else " (without ICP not available)"
    report = run_dir / html if html and (run_dir / html).is_file() else None
    return text + (f"; report: {report}" if report else "; no report written")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m pipelines.train_from_synthetic",
                                 description=__doc__.split("\n\n")[0],
                                 epilog=f"stages: {', '.join(STAGE_NAMES)}; presets: {', '.join(C.available_presets())}")
    ap.add_argument("--dataset", help="dataset (sets the config key dataset; default: the preset's, icbin)")
    ap.add_argument("--preset", help=f"configuration preset (default {C.DEFAULT_PRESET}, or the run's saved config.yaml)")
    ap.add_argument("--config", type=Path, help="YAML file of config keys applied on top of the preset")
    ap.add_argument("--out", type=Path, help="run folder (default runs/DATASET-PRESET)")
    ap.add_argument("--from-stage", choices=STAGE_NAMES, metavar="NAME",
                    help=f"rerun this stage and every later one ({', '.join(STAGE_NAMES)})")
    ap.add_argument("--nproc-per-node", type=int, metavar="N",
                    help="train with N processes on this node through torchrun (sets train.nproc_per_node)")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. train.epochs=3")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    overrides = ([f"dataset={args.dataset}"] if args.dataset else []) + list(args.overrides)
    if args.nproc_per_node is not None:
        overrides.append(f"train.nproc_per_node={args.nproc_per_node}")
    first = C.build_config(args.preset, args.config, overrides)
    run_dir = check_output_dir(args.out or Path("runs") / f"{first['dataset']}-{first['preset']}")
    saved = run_dir / C.CONFIG_FILE
    if args.preset is None and args.config is None and saved.is_file():
        print(f"[pipeline] continuing the configuration saved in {saved}", file=sys.stderr)
    cfg = C.resolve(C.build_config(args.preset, args.config, overrides, saved=saved))
    lock = lock_run_dir(run_dir)
    try:
        C.save(cfg, run_dir)
        console = Console()
        with RunLog(run_dir / "pipeline.log") as log:
            cmd = describe([sys.executable, "-m", "pipelines.train_from_synthetic",
                            *(sys.argv[1:] if argv is None else argv)])
            log.event(f"pipeline start: {cmd} (run folder {run_dir.resolve()}, preset {cfg['preset']}, "
                      f"dataset {cfg['dataset']})")
            console.line(f"[pipeline] run folder {run_dir}: preset {cfg['preset']}, dataset {cfg['dataset']}; "
                         f"log in {run_dir / 'pipeline.log'}")
            code, done, line = run_stages("pipeline", run_dir, cfg, STAGES, log, console, args.from_stage,
                                          summary_line)
            if code:
                return code
        console.line(f"[pipeline] {done}")
        print(line, flush=True)
        return 0
    finally:
        lock.close()


if __name__ == "__main__":
    run_cli(main)
