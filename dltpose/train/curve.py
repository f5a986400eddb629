"""Learning curves recorded during training: at fixed counts of training samples seen, the
network's weights (a snapshot) and its figures on the validation crops, beside the baseline that
needs no training.

    python -m dltpose.train ... --curve-every 4000     # a point every 4,000 samples, and one at 0

Each point of ``RUN/models/NAME/curve.json`` (:func:`dltpose.runs.curve_path`; this module reads
and writes it) holds:

* ``samples``: training samples seen (crops, summed over ranks), ``step``, ``lr``;
* ``train_seconds``: wall time spent in training steps (data loading, forward, backward and the
  optimiser), without validation, checkpoints and these points, so that curves of different
  runs compare by the training time they cost; ``train_loss``: the mean training loss since the
  previous point;
* ``snapshot``: the weights, ``RUN/models/NAME/curve/samples_NNNNNNNNN.pt``
  (:func:`dltpose.runs.snapshot_path`), which ``python -m dltpose.analysis --run RUN --curve``
  scores through the pose stage (AR with and without ICP);
* ``validation``: per object on the validation crops of training (no augmentation, targets as
  in training: canonical symmetric pose, target mask): ``radial_mae_mm`` (mean |predicted -
  target| radius over target pixels and channels) and ``surface_mm_p50`` (median distance
  between the DLT points of the predicted and of the target radial maps, mm).

The point at 0 samples is the untrained network (the weights training starts from). The document's
``baselines`` hold, per object, the same two figures for each crop's true per-channel mean radius
(``mean-radius``: what a network that learnt only each crop's scale would give).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dltpose import runs
from dltpose.bop.fileio import load_json, save_json
from dltpose.errors import DltposeError
from dltpose.learn.checkpoint import save_checkpoint
from dltpose.learn.samples import RADIAL_UNIT_MM
from dltpose.pose.dlt import solve_dlt

CURVE_KIND = "dltpose-learning-curve"


@dataclass
class _ObjectSums:
    abs_err_mm: float = 0.0
    n_values: int = 0
    surface: list = field(default_factory=list)

    def add(self, pred_dm: np.ndarray, target_dm: np.ndarray, keypoints_mm: np.ndarray) -> None:
        """pred/target (P, N_k) dm on the target pixels of some crops."""
        if not len(target_dm):
            return
        p, t = pred_dm.astype(np.float64) * RADIAL_UNIT_MM, target_dm.astype(np.float64) * RADIAL_UNIT_MM
        self.abs_err_mm += float(np.abs(p - t).sum())
        self.n_values += int(t.size)
        self.surface.append(np.linalg.norm(solve_dlt(p, keypoints_mm) - solve_dlt(t, keypoints_mm), axis=1))

    def figures(self) -> dict:
        s = np.concatenate(self.surface) if self.surface else np.zeros(0)
        return {"radial_mae_mm": self.abs_err_mm / self.n_values if self.n_values else None,
                "surface_mm_p50": float(np.median(s)) if s.size else None, "pixels": int(s.size)}


def crop_mean_radius(radial_dm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, N_k, S, S): each crop's per-channel mean target radius over its target pixels
    (``mask`` (B, 1, S, S) > 0.5), constant over the crop."""
    m = (mask > 0.5).to(radial_dm.dtype)
    mean = (radial_dm * m).sum(dim=(2, 3)) / m.sum(dim=(2, 3)).clamp(min=1.0)
    return mean[:, :, None, None].expand_as(radial_dm)


class ValidationCrops:
    """The validation crops, decoded once and kept in memory (they are not augmented), and the
    figures of a network on them (see the module docstring).

    ``batches``: an iterable of InstanceDataset batches; ``keypoints_mm``: per object index the
    (N_k, 3) keypoints; ``obj_ids``: the object of each index."""

    def __init__(self, batches, obj_ids: list[int], keypoints_mm: list[np.ndarray]):
        keep = ("input", "radial", "target_mask", "obj_index")
        self.batches = [{k: b[k] for k in keep} for b in batches]
        self.obj_ids = list(obj_ids)
        self.keypoints_mm = [np.asarray(k, dtype=np.float64) for k in keypoints_mm]

    def _figures(self, predict) -> dict[str, dict]:
        sums = [_ObjectSums() for _ in self.obj_ids]
        for b in self.batches:
            pred = predict(b).detach().cpu()
            m = b["target_mask"][:, 0] > 0.5
            for i in range(len(self.obj_ids)):
                sel = (b["obj_index"] == i)[:, None, None] & m
                if not sel.any():
                    continue
                pick = sel.nonzero(as_tuple=True)
                p = pred.permute(0, 2, 3, 1)[pick].numpy()
                t = b["radial"].permute(0, 2, 3, 1)[pick].numpy()
                sums[i].add(p, t, self.keypoints_mm[i])
        return {str(o): s.figures() for o, s in zip(self.obj_ids, sums)}

    def network_figures(self, model: torch.nn.Module, device: torch.device) -> dict[str, dict]:
        was_training = model.training
        model.eval()
        multi = len(self.obj_ids) > 1
        with torch.no_grad():
            out = self._figures(lambda b: model(b["input"].to(device),
                                                b["obj_index"].to(device) if multi else None)["radial"])
        model.train(was_training)
        return out

    def mean_radius_figures(self) -> dict[str, dict]:
        return self._figures(lambda b: crop_mean_radius(b["radial"], b["target_mask"]))


class CurveRecorder:
    """Writes the points of one model's learning curve (module docstring) every ``every`` samples.

    ``state()`` / ``from_state`` carry it through a checkpoint, so that ``--resume`` continues the
    same curve."""

    def __init__(self, model_folder: Path, every: int, val: ValidationCrops, meta: dict,
                 points: list | None = None, next_at: int = 0):
        if every < 1:
            raise ValueError(f"curve_every must be >= 1 samples, got {every}")
        self.folder = Path(model_folder)
        self.every = int(every)
        self.val = val
        self.meta = dict(meta)
        self.points = list(points or [])
        self.next_at = int(next_at)
        self.baselines = {"mean-radius": val.mean_radius_figures()}
        self._loss_sum, self._loss_n = 0.0, 0

    def add_loss(self, loss: float) -> None:
        self._loss_sum += float(loss)
        self._loss_n += 1

    def due(self, samples: int) -> bool:
        return samples >= self.next_at

    def record(self, model: torch.nn.Module, device: torch.device, *, samples: int, step: int,
               train_seconds: float, lr: float, network: dict) -> float:
        """Save the snapshot and the point for ``samples``; returns the seconds it took (which
        are not training time)."""
        t0 = time.perf_counter()
        snap = runs.snapshot_path(self.folder, samples)
        save_checkpoint(snap, {"kind": CURVE_KIND, "network": network, "model": model.state_dict(),
                               "samples": int(samples), "step": int(step)})
        self.points.append({
            "samples": int(samples), "step": int(step), "train_seconds": float(train_seconds), "lr": float(lr),
            "train_loss": self._loss_sum / self._loss_n if self._loss_n else None,
            "snapshot": str(snap.relative_to(self.folder)),
            "validation": self.val.network_figures(model, device)})
        self._loss_sum, self._loss_n = 0.0, 0
        while self.next_at <= samples:
            self.next_at += self.every
        self.save()
        return time.perf_counter() - t0

    def document(self) -> dict:
        return {"kind": CURVE_KIND, **self.meta, "every_samples": self.every, "baselines": self.baselines,
                "points": self.points}

    def save(self) -> None:
        save_json(runs.curve_path(self.folder), self.document())

    def state(self) -> dict:
        return {"points": self.points, "next_at": self.next_at}


def load_curve(model_folder: str | Path) -> dict:
    """The curve document of ``RUN/models/NAME`` (see the module docstring)."""
    path = runs.curve_path(model_folder)
    doc = load_json(path)
    if not isinstance(doc, dict) or doc.get("kind") != CURVE_KIND or not isinstance(doc.get("points"), list):
        raise DltposeError(f"{path}: not a learning curve of dltpose.train (field 'kind' must be {CURVE_KIND!r})")
    return doc
