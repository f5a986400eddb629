"""Inference cost of DLTPose by stage: detector, network, DLT, RANSAC, ICP; ms per image and
per instance, for each backbone.

    python -m bench.infer [--json] [--data DIR] [--backbones resnet18,resnet152] [--images 4]
        [--detectors resnet18,resnet50] [--crop 128] [--run RUN]

Data: a test split generated here (``datagen.render``, IC-BIN, pyrender, 640x480, 1 scene of 4
frames) unless ``--data DIR`` names one (``DIR/icbin/test``). Instances: the ground-truth visible
masks (oracle detections). The network runs on each image's instances as one batch with
untrained weights (its cost does not depend on them); the pose stage (DLT refined, RANSAC-Umeyama,
ICP) runs on the exact radial maps of the EXR, so that its cost is that of a well-trained network's
output. Detector rows time one Mask R-CNN pass per image (untrained, min_size 480), apart from
the pose stage. ``--run RUN`` (a ``dltpose.train`` run folder) adds rows for its trained
networks: the pose stage on *their* radial maps, which is slower than on exact ones (RANSAC finds
fewer consistent samples, ICP starts farther away and tries the shape's half-turns); the crops
then take the run's crop size. Device: CUDA when present, else CPU; each stage's time is measured
around it.
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.report import emit, parser


def make_split(root: Path) -> None:
    subprocess.run([sys.executable, "-m", "datagen.render", "--dataset", "icbin", "--renderer", "pyrender",
                    "--scenes", "1", "--frames-per-scene", "4", "--seed", "31", "--split", "test",
                    "--out", str(root)], check=True, capture_output=True)


def sample_points(s: dict, crop: int) -> tuple[np.ndarray, np.ndarray]:
    """(mask (S, S) bool, camera points (S, S, 3) mm) of an InstanceDataset sample: the target
    pixels with depth and the back-projection of every crop pixel, as inference builds them."""
    from dltpose.learn.crop import CropInfo, backproject_crop
    depth = s["depth_mm"][0].numpy()
    info = CropInfo(s["src_rows"].numpy(), s["src_cols"].numpy(), np.zeros(4), s["K_crop"].numpy(), crop)
    return (s["target_mask"][0].numpy() > 0.5) & (depth > 0), backproject_crop(depth, info, s["K"].numpy().astype(np.float64))


def pose_row(what: str, model: str, n_images: int, n_inst: int, t_net: float, tm: dict, device: torch.device) -> dict:
    """A table row from the seconds spent: network ``t_net`` and ``tm``'s dlt / ransac / icp."""
    stages = ("dlt", "ransac", "icp")            # tm also counts RANSAC failures: not a time
    total = t_net + sum(tm[k] for k in stages)
    return {"what": what, "model": model, "images": n_images, "instances": n_inst,
            "network_ms_img": 1000 * t_net / n_images, **{f"{k}_ms_img": 1000 * tm[k] / n_images for k in stages},
            "pose_stage_ms_inst": 1000 * total / max(n_inst, 1), "ms_per_image": 1000 * total / n_images,
            "device": device.type}


def trained_rows(run: Path, root: Path, n_images: int, device: torch.device) -> list[dict]:
    """One row per trained network of ``run``: its forward pass per image (all instances of an
    image in one batch) and the pose stage on its outputs, on the split's first images."""
    from dltpose.learn.samples import InstanceDataset
    from dltpose.infer import load_pose_models, load_surfaces, pose_from_radial
    models = load_pose_models(run, device)
    rows = []
    for name in sorted({pm.name for pm in models.values()}):
        pm = next(p for p in models.values() if p.name == name)
        ds = InstanceDataset(root / "icbin", "test", obj_ids=pm.obj_ids, crop_size=pm.crop_size, pad=pm.pad)
        groups = ds.image_groups()[:n_images]
        surfaces = load_surfaces(root / "icbin" / "models", pm.obj_ids)
        tm = dict.fromkeys(("dlt", "ransac", "icp"), 0.0)
        t_net, n_inst = 0.0, 0
        for gi, g in enumerate(groups):
            ss = [ds[i] for i in g]
            x = torch.stack([s["input"] for s in ss]).to(device)
            idx = torch.tensor([pm.obj_index(int(s["obj_id"])) for s in ss], device=device) if len(pm.obj_ids) > 1 else None
            with torch.no_grad():
                if gi == 0:
                    pm.net(x, idx)                  # warm-up
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                radial = pm.net(x, idx)["radial"].float().cpu().numpy()
                t_net += time.perf_counter() - t0
            for k, s in enumerate(ss):
                m, cam = sample_points(s, pm.crop_size)
                o = int(s["obj_id"])
                pose_from_radial(radial[k], m, cam, pm.keypoints_mm[o], pm.diameter_mm[o], surfaces[o], True, 0, tm)
                n_inst += 1
        rows.append(pose_row("pose (trained)", f"{run.name}/{name}", len(groups), n_inst, t_net, tm, device))
    return rows


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--backbones", default="resnet18,resnet152")
    ap.add_argument("--detectors", default="resnet18,resnet50")
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--crop", type=int, default=128)
    ap.add_argument("--run", type=Path, help="also time the pose stage on this training run's networks' outputs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_infer_") as tmp:     # removed at the end, also on errors
        run(args, Path(tmp))


def run(args, tmp: Path) -> None:
    from dltpose.infer import load_surfaces, pose_from_radial
    from dltpose.learn.network import RadialNet
    from dltpose.learn.samples import InstanceDataset

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    root = args.data or tmp
    if args.data is None:
        make_split(root)
    ds = InstanceDataset(root / "icbin", "test", crop_size=args.crop)
    groups = ds.image_groups()[:args.images]
    surfaces = load_surfaces(root / "icbin" / "models", ds.obj_ids)
    rows = []
    n_inst = sum(len(g) for g in groups)

    # Pose stage on exact radial maps (backbone-independent).
    tm = dict.fromkeys(("dlt", "ransac", "icp"), 0.0)
    samples = {i: ds[i] for g in groups for i in g}
    for i, s in samples.items():
        m, cam = sample_points(s, args.crop)
        radial = s["radial"].numpy()
        spec = ds.specs[int(s["obj_id"])]
        pose_from_radial(radial, m, cam, spec.keypoints, spec.info.diameter_mm, surfaces[spec.obj_id], True, 0, tm)

    for bb in args.backbones.split(","):
        torch.manual_seed(0)
        net = RadialNet(ds.num_keypoints, bb, n_objects=len(ds.obj_ids)).to(device).eval()
        t_net = 0.0
        for gi, g in enumerate(groups):
            x = torch.stack([samples[i]["input"] for i in g]).to(device)
            idx = torch.stack([samples[i]["obj_index"] for i in g]).to(device)
            with torch.no_grad():
                if gi == 0:
                    net(x, idx)                     # warm-up
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                net(x, idx)
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t_net += time.perf_counter() - t0
        rows.append(pose_row("pose", bb, len(groups), n_inst, t_net, tm, device))

    if args.run is not None:
        rows += trained_rows(args.run, root, args.images, device)

    from dltpose.bop.images import read_rgb
    from dltpose.bop import layout
    from dltpose.detector.model import build_maskrcnn
    imgs = []
    for g in groups:
        r = ds.refs[g[0]]
        imgs.append(read_rgb(layout.image_path(layout.scene_dir(root / "icbin" / "test", r.scene_id), r.im_id)))
    for bb in (b for b in args.detectors.split(",") if b):
        torch.manual_seed(0)
        model = build_maskrcnn(len(ds.obj_ids) + 1, backbone=bb, min_size=480, max_size=640).to(device).eval()
        t = 0.0
        for k, im in enumerate(imgs):
            x = [torch.from_numpy(im).permute(2, 0, 1).float().div(255).to(device)]
            with torch.no_grad():
                if k == 0:
                    model(x)
                t0 = time.perf_counter()
                model(x)
                if device.type == "cuda":
                    torch.cuda.synchronize()
                t += time.perf_counter() - t0
        rows.append({"what": "detector", "model": f"maskrcnn-{bb}-fpn", "images": len(imgs),
                     "ms_per_image": 1000 * t / len(imgs), "device": device.type})
    emit(f"DLTPose inference cost (IC-BIN test split, {root})",
         ["what", "model", "images", "instances", "network_ms_img", "dlt_ms_img", "ransac_ms_img", "icp_ms_img",
          "pose_stage_ms_inst", "ms_per_image", "device"], rows, args.json, crop=args.crop)


if __name__ == "__main__":
    main()
