"""Train DLTPose's radial-map network on generated data.

    python -m dltpose.train --data DIR --dataset icbin [--split train_pbr] [--obj-ids 1,2 | --per-dataset]
        [--backbone resnet18] [--decoder-width W] [--min-visib 0.1] [--mix-images 8] [--epochs E] [--batch-size B] [--crop-size 128] [--input xyz|minmax] [--lr 1e-3]
        [--val-fraction 0.1] [--workers K] [--seed S] [--max-steps N] [--pretrained FILE.pth]
        [--pseudo-symmetries auto|none|FILE.json] [--schedule plateau|cosine] [--precision fp32|bf16|auto] [--no-augment | --augment-set KEY=VALUE ...]
        [--curve-every SAMPLES] [--device auto|cpu|cuda[:N]] [--out RUN] [--resume]

DIR is the folder given to ``datagen.render --out``: it holds ``DIR/DATASET/SPLIT/...`` (BOP
layout + ``gt/IMID.exr``) with ``DIR/DATASET/{models,keypoints}``. One model per object by
default (``RUN/models/obj_OBJID/``), or one for the whole dataset with ``--per-dataset``
(``RUN/models/all/``). Each model folder holds ``last.pt`` (every epoch), ``best.pt`` (lowest
validation loss), ``model.json`` (what inference needs: network config, objects, keypoints in mm)
and ``tb/`` (TensorBoard: losses, learning rate, radial maps and the surface error of the points
the DLT makes from them).

Training (paper Sec. 4): Adam at ``--lr``, ReduceLROnPlateau (factor 0.1) on the validation loss
(or ``--schedule cosine``: half a cosine to 0 over all steps), in float32 or, with ``--precision
bf16``, with the convolutions in bfloat16 (the weights stay float32); inputs augmented by
:class:`dltpose.learn.augment.AugmentConfig` (``--augment-set`` changes its fields);
loss λ1 L_R + λ2 L_C + λ3 L_P with (0.6, 0.2, 0.2) for asymmetric and pseudo-symmetric objects and
(1, 0, 0) for symmetric ones (``--weights`` and ``--symmetric-weights`` override). Validation:
the last ``--val-fraction`` of the scenes (at least one; with a single scene, that scene). The
epoch's sample order, the augmentation of each sample and torch's random state are all derived
from (seed, epoch), so ``--resume`` from ``last.pt`` gives the same weights as an uninterrupted
run. Multi-GPU / multi-node: launch with ``torchrun --nproc-per-node N -m dltpose.train ...``
(DistributedDataParallel; NCCL on GPUs, gloo on CPUs); rank 0 writes checkpoints and logs.

This module is the command line; the loop is :mod:`dltpose.train.loop`.
"""
from __future__ import annotations

import argparse
import os
import time
from typing import Sequence

from dltpose.cli import add_device_argument, check_output_dir
from dltpose.errors import DltposeError
from dltpose.learn.augment import AugmentConfig
from dltpose.learn.backbones import BACKBONES, pretrained_check
from dltpose.learn.inputs import INPUT_MODES, XYZ_MODES
from dltpose.learn.network import HEADS
from dltpose.learn.precision import PRECISIONS
from dltpose.train.loop import TrainConfig, train


def _ids(s: str) -> list[int]:
    try:
        return sorted({int(x) for x in s.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids, got {s!r}") from None


def parse_args(argv: Sequence[str] | None) -> tuple[TrainConfig, bool]:
    ap = argparse.ArgumentParser(prog="python -m dltpose.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="the folder given to datagen.render --out (holds DATASET/SPLIT)")
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--split", default="train_pbr")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--obj-ids", type=_ids, help="objects to train (default: all of models_info)")
    g.add_argument("--per-dataset", action="store_true", help="one network for all objects instead of one each")
    ap.add_argument("--backbone", default="resnet18", choices=BACKBONES, metavar="NAME",
                    help=f"encoder: {', '.join(BACKBONES)} (resnetD-wM: slim ResNets for a few CPU cores, "
                         f"dltpose.learn.backbones; --pretrained fits the torchvision ones only)")
    ap.add_argument("--decoder-width", type=int, help="decoder width w: stages of 8w, 4w, 2w, w, w channels "
                    "(default: the encoder's skip widths; 16 is a fast CPU setting)")
    ap.add_argument("--min-visib", type=float, default=0.1, help="train on instances at least this visible")
    ap.add_argument("--mix-images", type=int, default=8, help="batches mix the instances of this many images at a "
                    "time, each frame still decoded once per epoch (1: one image's instances per batch)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--crop-size", type=int, default=128, help="network input side, px (multiple of 32)")
    ap.add_argument("--input", default="xyz", choices=tuple(INPUT_MODES),
                    help="network input: xyz (RGB + metric camera-frame points, default), xyzrel (xyz and the "
                         "colour relative to the crop's mean colour) or minmax (the paper's RGB + min-max "
                         "normalised depth)")
    ap.add_argument("--head", default="radial", choices=HEADS,
                    help="radial: the head outputs the radial maps (the paper's); offsets: it outputs each keypoint's "
                         "camera-frame position per pixel and the radial maps are their distances to the pixel's "
                         "input point (needs --input xyz)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--patience", type=int, default=3, help="ReduceLROnPlateau patience, epochs")
    ap.add_argument("--val-fraction", type=float, default=0.1, help="fraction of scenes held out for validation")
    ap.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, help="at most this many steps per epoch")
    ap.add_argument("--pretrained", help="local torchvision ResNet state_dict (.pth) for the encoder")
    ap.add_argument("--pseudo-symmetries", default="none", help="none (default), auto, or a JSON file (see docs)")
    ap.add_argument("--radial-twins", action="store_true", help="L_R takes the minimum over the pseudo-symmetries "
                    "too, as L_P does (needs --pseudo-symmetries)")
    ap.add_argument("--schedule", default="plateau", choices=("plateau", "cosine"),
                    help="plateau: ReduceLROnPlateau on the validation loss (--patience); cosine: from --lr to 0 "
                         "over all steps")
    ap.add_argument("--precision", default="fp32", choices=PRECISIONS,
                    help="fp32 (default), bf16 or auto: bf16 runs the training step's convolutions in bfloat16 "
                         "(torch.autocast; the head, losses, weights and optimiser stay float32, inference runs in "
                         "float32): about 1.3x the samples/s on a CPU with AVX512-BF16 (python -m bench.train "
                         "--precisions fp32,bf16); auto is bf16 where the CPU or GPU has bfloat16 arithmetic, else fp32")
    ap.add_argument("--weights", type=float, nargs=3, default=[0.6, 0.2, 0.2], metavar=("L1", "L2", "L3"))
    ap.add_argument("--symmetric-weights", type=float, nargs=3, default=[1.0, 0.0, 0.0], metavar=("L1", "L2", "L3"))
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--augment-set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="augmentation strengths and probabilities that differ from the defaults, e.g. hue_deg=4 "
                         "p_colour=0.5 (the fields of dltpose.learn.augment.AugmentConfig)")
    ap.add_argument("--curve-every", type=int, metavar="SAMPLES",
                    help="record a learning-curve point every SAMPLES training samples (and one at 0): the weights "
                         "and the validation crops' radial error and DLT surface error, in RUN/models/NAME/curve.json "
                         "(score its points through the pose stage with python -m dltpose.analysis --run RUN --curve)")
    ap.add_argument("--store-mb", type=float, default=2048.0, metavar="MIB",
                    help="keep up to MIB MiB of decoded crop windows with their targets in memory per dataset (and "
                         "per DataLoader worker), so that each frame is decoded and each target computed once; the "
                         "samples are the same bytes with any value (0: decode every time; default 2048)")
    add_device_argument(ap)
    ap.add_argument("--out", default="runs/dltpose", help="run folder (default runs/dltpose)")
    ap.add_argument("--resume", action="store_true", help="continue from each model's last.pt")
    ap.add_argument("--skip-file-check", action="store_true",
                    help="do not read every frame's file headers before training (they are by default, so that a "
                         "truncated file stops the run at once)")
    a = ap.parse_args(argv)
    if a.epochs < 1 or a.batch_size < 1 or a.crop_size % 32 or a.crop_size < 32 or a.mix_images < 1:
        ap.error("--epochs, --batch-size and --mix-images must be >= 1 and --crop-size a positive multiple of 32")
    if not 0.0 <= a.val_fraction < 1.0:
        ap.error(f"--val-fraction must be in [0, 1), got {a.val_fraction}")
    if not a.store_mb >= 0:
        ap.error(f"--store-mb must be >= 0 MiB, got {a.store_mb}")
    if a.curve_every is not None and a.curve_every < 1:
        ap.error(f"--curve-every must be >= 1 samples, got {a.curve_every}")
    if a.head == "offsets" and a.input not in XYZ_MODES:
        ap.error(f"--head offsets reads the pixel's camera-frame point: it needs --input {' or '.join(XYZ_MODES)}")
    if a.pretrained is not None:
        try:
            pretrained_check(a.backbone)
        except ValueError as exc:
            ap.error(f"--pretrained: {exc}")
    if a.radial_twins and a.pseudo_symmetries == "none":
        ap.error("--radial-twins takes the minimum over the pseudo-symmetries: give --pseudo-symmetries auto or FILE.json")
    if a.augment_set and a.no_augment:
        ap.error("--augment-set changes the augmentation that --no-augment turns off: give one of them")
    try:
        augment_set = AugmentConfig.parse_settings(a.augment_set)
    except DltposeError as exc:
        ap.error(f"--augment-set: {exc}")
    check_output_dir(a.out)
    cfg = TrainConfig(data=a.data, dataset=a.dataset, split=a.split, obj_ids=a.obj_ids, per_dataset=a.per_dataset,
                      backbone=a.backbone, decoder_width=a.decoder_width, min_visib=a.min_visib, mix_images=a.mix_images, epochs=a.epochs, batch_size=a.batch_size, crop_size=a.crop_size, input=a.input, head=a.head, lr=a.lr,
                      patience=a.patience, val_fraction=a.val_fraction, workers=a.workers, seed=a.seed,
                      max_steps=a.max_steps, pretrained=a.pretrained, pseudo_symmetries=a.pseudo_symmetries, radial_twins=a.radial_twins, schedule=a.schedule, precision=a.precision,
                      weights=list(a.weights), symmetric_weights=list(a.symmetric_weights), augment=not a.no_augment, augment_set=augment_set, curve_every=a.curve_every, check_files=not a.skip_file_check, store_mb=a.store_mb,
                      device=a.device, out=a.out)
    return cfg, a.resume


def main(argv: Sequence[str] | None = None) -> int:
    cfg, resume = parse_args(argv)
    t0 = time.perf_counter()
    res = train(cfg, resume)
    if int(os.environ.get("RANK", "0")) == 0:
        for r in res:
            print(f"trained {r['name']} (objects {r['obj_ids']}): best validation loss {r['best_val']:.4f}; "
                  f"checkpoints in {r['dir']}")
        print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
