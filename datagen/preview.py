"""A picture of one generated frame and its ground truth.

    python -m datagen.preview --data OUT/DATASET [--split train_pbr] [--scene 0] [--frame 0] --out FILE.png

Panels: RGB, depth (mm), instance ids, the first radial channel (mm) and the NOCS map as colour.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.bop import layout
from dltpose.bop.fileio import atomic_path
from dltpose.bop.gt_exr import read_gt_exr
from dltpose.bop.images import read_rgb
from dltpose.cli import run_cli


def preview(data: Path, split: str, scene_id: int, im_id: int, out: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = layout.scene_dir(data / split, scene_id)
    rgb = read_rgb(layout.image_path(s, im_id))
    g = read_gt_exr(layout.gt_exr_path(s, im_id))
    obj = g.instance > 0
    depth = np.where(g.depth_mm > 0, g.depth_mm, np.nan)
    inst = np.where(obj, g.instance.astype(float), np.nan)
    radial = np.where(obj, g.radial_mm[..., 0], np.nan) if g.radial_mm.shape[2] else np.full(obj.shape, np.nan)
    nocs = np.where(obj[..., None], np.clip(g.nocs, 0, 1), 0.0)
    fig, axes = plt.subplots(1, 5, figsize=(20, 3.6))
    panels = [(rgb, "RGB", None), (depth, "depth (mm)", "viridis"), (inst, "instance", "tab20"),
              (radial, "radial.0 (mm)", "magma"), (nocs, "NOCS (x, y, z as RGB)", None)]
    for ax, (img, title, cmap) in zip(axes, panels):
        im = ax.imshow(img, cmap=cmap, interpolation="nearest")
        ax.set_title(title)
        ax.axis("off")
        if cmap in ("viridis", "magma"):
            fig.colorbar(im, ax=ax, fraction=0.035)
    fig.suptitle(f"{data.name} {split} scene {scene_id} frame {im_id}")
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m datagen.preview", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="OUT/DATASET folder")
    ap.add_argument("--split", default="train_pbr")
    ap.add_argument("--scene", type=int, default=0)
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    print(f"wrote {preview(args.data, args.split, args.scene, args.frame, args.out)}")
    return 0


if __name__ == "__main__":
    run_cli(main)
