"""The one-minute check (``./dev.sh quick``): check the default dataset, generate a small
synthetic IC-BIN set and draw one frame with its ground truth.

    python -m pipelines.demo [--out out/demo] [--renderer pyrender|blender] [--scenes 2] [--frames 4]

It only wires existing commands together (``dltpose.dataset_info``, ``datagen.render``,
``datagen.preview``); the full generate -> train -> evaluate job is
:mod:`pipelines.train_from_synthetic`.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from datagen import preview, render
from dltpose.datasets import info as dataset_info
from dltpose.cli import run_cli


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/demo"))
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--bop-path")
    ap.add_argument("--renderer", choices=("pyrender", "blender"), default="pyrender",
                    help="pyrender (default here: seconds) or blender (Cycles: seconds per frame)")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args(argv)
    common = ["--dataset", args.dataset] + (["--bop-path", args.bop_path] if args.bop_path else [])
    print("== 1/3 dataset check")
    code = dataset_info.main(common)
    if code:
        return code
    print("\n== 2/3 synthetic data")
    render.main(common + ["--out", str(args.out), "--renderer", args.renderer, "--scenes", str(args.scenes),
                          "--frames-per-scene", str(args.frames)])
    print("\n== 3/3 preview")
    name = args.dataset
    out = preview.preview(args.out / name, "train_pbr", 0, 0, args.out / f"{name}_preview.png")
    print(f"wrote {out}: RGB, depth, instances, a radial map and the NOCS map of scene 0, frame 0")
    return 0


if __name__ == "__main__":
    run_cli(main)
