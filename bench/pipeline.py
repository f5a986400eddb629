"""Wall time of each stage of the main pipeline for a preset.

    python -m bench.pipeline [--json] [--preset tiny] [--out DIR] [KEY=VALUE ...]

Runs ``python -m pipelines.train_from_synthetic --preset PRESET --out DIR [KEY=VALUE ...]`` (its
progress goes to stderr), then prints the seconds of every stage as the stage records
(``DIR/stages/*.json``) hold them, with their share of the total and the run's AR. DIR defaults
to a new temporary folder, so every stage runs; with an existing run folder the stages that are
up to date are skipped and their earlier seconds are shown (column ``this_run``).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from bench.report import emit, parser
from pipelines.stages import STAGE_NAMES
from pipelines.train_from_synthetic import read_ar


def stage_rows(run_dir: Path, ran: dict[str, str] | None = None) -> list[dict]:
    """One row per stage record of ``run_dir`` in pipeline order: status, mode, attempts,
    seconds and share of the total seconds."""
    recs = []
    for name in STAGE_NAMES:
        p = run_dir / "stages" / f"{name}.json"
        if p.is_file():
            recs.append(json.loads(p.read_text(encoding="utf-8")))
    total = sum(float(r.get("seconds") or 0.0) for r in recs)
    rows = []
    for r in recs:
        s = float(r.get("seconds") or 0.0)
        rows.append({"stage": r["name"], "status": r.get("status", ""), "mode": r.get("mode", ""),
                     "attempts": r.get("attempts", ""), "this_run": (ran or {}).get(r["name"], ""),
                     "seconds": s, "share_pct": 100.0 * s / total if total > 0 else 0.0})
    return rows


def _actions(log: Path, since: int) -> dict[str, str]:
    """What the pipeline did with each stage in the run that appended to ``log`` after byte ``since``."""
    out = {}
    with open(log, encoding="utf-8", errors="replace") as f:
        f.seek(since)
        for line in f:
            for name in STAGE_NAMES:
                tag = f" stage {name}: "
                if tag in line:
                    rest = line.split(tag, 1)[1]
                    out[name] = ("ran" if rest.startswith("start") else "skipped" if rest.startswith("up to date")
                                 else "not needed" if rest.startswith("not needed") else out.get(name, ""))
    return out


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--preset", help="preset (default tiny; with an existing --out, its saved configuration)")
    ap.add_argument("--out", type=Path, help="run folder (default: a new temporary folder)")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides for the pipeline")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix=f"bench_pipeline_{args.preset or 'tiny'}_"))
    preset = args.preset or (None if (out / "config.yaml").is_file() else "tiny")
    log = out / "pipeline.log"
    since = log.stat().st_size if log.is_file() else 0
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pipelines.train_from_synthetic", *(["--preset", preset] if preset else []),
                        "--out", str(out), *args.overrides], stdout=sys.stderr)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"bench.pipeline: the pipeline failed with exit status {r.returncode}; see {log}")
    rows = stage_rows(out, _actions(log, since))
    ar, ar0 = read_ar(out / "eval" / "scores.json"), read_ar(out / "eval_noicp" / "scores.json")
    name = preset or (yaml.safe_load((out / "config.yaml").read_text(encoding="utf-8")) or {}).get("preset", "saved")
    emit(f"pipelines.train_from_synthetic, preset {name}: seconds per stage",
         ["stage", "status", "mode", "attempts", "this_run", "seconds", "share_pct"], rows, args.json,
         preset=name, run_dir=str(out), total_stage_s=sum(r["seconds"] for r in rows),
         wall_s=wall, AR=ar, AR_without_icp=ar0)


if __name__ == "__main__":
    main()
