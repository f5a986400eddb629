"""What inference loads once per run: the trained networks (``RUN/models/NAME``, through their
model cards) and, per object, the model surface that ICP aligns (samples, normals, their
nearest-sample lookup and the half-turns tried as extra starts). Object frame, mm."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dltpose import runs
from dltpose.bop import layout
from dltpose.bop.models import load_model
from dltpose.bop.models_info import load_models_info
from dltpose.errors import DatasetNotFoundError, DltposeError
from dltpose.geometry.shape import sample_surface
from dltpose.infer.settings import (GRID_VOXEL_RANGE_MM, GRID_VOXELS_PER_DIAGONAL, ICP_HALF_TURNS, ICP_MAX_DIST_RANGE_MM,
                                    SURFACE_SAMPLES)
from dltpose.learn.checkpoint import load_checkpoint
from dltpose.learn.inputs import LEGACY_INPUT
from dltpose.learn.model_card import ModelCard
from dltpose.learn.network import build_network
from dltpose.learn.samples import InstanceDataset
from dltpose.pose.icp_starts import half_turns
from dltpose.pose.nearest_grid import NearestGrid



@dataclass
class RadialModel:
    """What turns an image's instance crops into radial maps, and the objects it serves: a trained
    network (:class:`PoseModel`) or the training targets (:class:`OracleRadial`)."""
    name: str
    obj_ids: list[int]
    crop_size: int                       # crop side, px
    pad: float                           # crop box = mask box grown by this factor
    keypoints_mm: dict[int, np.ndarray]  # per object (N_k, 3), object frame
    diameter_mm: dict[int, float]
    input_mode: str = LEGACY_INPUT       # the network input encoding (:mod:`dltpose.learn.inputs`)

    def obj_index(self, obj_id: int) -> int:
        return self.obj_ids.index(obj_id)

    def predict(self, inputs: np.ndarray, detections: list, crops: list, image: tuple[int, int] | None,
                device: torch.device) -> np.ndarray:
        """(B, N_k, S, S) float32 radial maps (dm) of B instances of one image: ``inputs`` (B, C, S,
        S) the network inputs of :func:`dltpose.learn.inputs.encode_image` (``input_mode``), ``detections`` and
        ``crops`` (:class:`~dltpose.learn.crop.CropInfo`) one per instance, ``image`` (scene_id,
        im_id) the image they come from."""
        raise NotImplementedError


@dataclass
class PoseModel(RadialModel):
    """One trained network (from ``RUN/models/NAME``)."""
    net: torch.nn.Module = None

    def predict(self, inputs, detections, crops, image, device):
        with torch.no_grad():
            x = torch.from_numpy(inputs).to(device)
            idx = (torch.tensor([self.obj_index(d.obj_id) for d in detections], device=device)
                   if len(self.obj_ids) > 1 else None)
            return self.net(x, idx)["radial"].float().cpu().numpy()


@dataclass
class OracleRadial(RadialModel):
    """The radial maps a perfect network would output: each instance's training target, read from
    the split's ``gt/IMID.exr`` through :meth:`dltpose.learn.samples.InstanceDataset.radial_target`
    (the same canonical symmetric pose and units as training). Needs ground-truth detections
    (their ``gt_id``) and the image they come from."""
    targets: InstanceDataset = None

    def predict(self, inputs, detections, crops, image, device):
        if image is None or any(getattr(d, "gt_id", None) is None for d in detections):
            raise DltposeError("oracle radial maps need ground-truth detections (--oracle-masks) and the image id")
        return np.stack([self.targets.radial_target(image[0], image[1], d.gt_id, c)
                         for d, c in zip(detections, crops)])


def oracle_radial_models(dataset_dir: Path, split: str, crop_size: int, pad: float = 1.2,
                         min_visib: float = 0.1) -> dict[int, OracleRadial]:
    """``{obj_id: OracleRadial}`` for every object of ``DATASET/models/models_info.json``, keypoints
    from ``DATASET/keypoints`` (those the EXR's radial channels refer to)."""
    targets = InstanceDataset(dataset_dir, split, crop_size=crop_size, pad=pad, min_visib=min_visib, augment=None,
                              cache_frames=2)
    model = OracleRadial(name="oracle-radial", obj_ids=list(targets.obj_ids), crop_size=int(crop_size), pad=float(pad),
                         keypoints_mm={o: s.keypoints for o, s in targets.specs.items()},
                         diameter_mm={o: s.info.diameter_mm for o, s in targets.specs.items()}, targets=targets)
    return {o: model for o in model.obj_ids}


def load_pose_models(run: Path, device: torch.device) -> dict[int, PoseModel]:
    """``{obj_id: PoseModel}`` from every ``RUN/models/*/`` with a model card (``best.pt``, else
    ``last.pt``)."""
    out: dict[int, PoseModel] = {}
    folders = runs.trained_model_dirs(run)
    if not folders:
        raise DatasetNotFoundError(f"{runs.models_dir(run)}: no trained models (RUN/models/NAME/model.json); "
                                   f"train with python -m dltpose.train --out {run}")
    for f in folders:
        card = ModelCard.load(runs.model_card_path(f))
        ck = load_checkpoint(runs.best_or_last(f), map_location=device)
        net = build_network(ck["network"]).to(device)
        net.load_state_dict(ck["model"])
        net.eval()
        pm = PoseModel(name=f.name, obj_ids=list(card.obj_ids), crop_size=card.crop_size, pad=card.pad,
                       keypoints_mm={o: c.keypoints_mm for o, c in card.objects.items()},
                       diameter_mm={o: c.diameter_mm for o, c in card.objects.items()}, input_mode=card.input,
                       net=net)
        for o in pm.obj_ids:
            out[o] = pm
    return out


@dataclass
class SurfaceModel:
    """Model surface samples and normals (object frame, mm), their nearest-sample lookup
    (:class:`dltpose.pose.nearest_grid.NearestGrid`) for ICP and the half-turns whose ICP starts are
    tried too (:func:`dltpose.pose.icp_starts.half_turns`)."""
    pts: np.ndarray
    normals: np.ndarray
    tree: object
    turns: list = field(default_factory=list)


def load_surfaces(models_dir: Path, obj_ids, seed: int = 0, infos: dict | None = None) -> dict[int, SurfaceModel]:
    """``{obj_id: SurfaceModel}`` from ``models_dir`` (BOP models, mm); ``infos`` the parsed
    models_info (symmetries decide the half-turns; None: read ``models_info.json`` when there)."""
    if infos is None and layout.models_info_path(models_dir).is_file():
        infos = load_models_info(layout.models_info_path(models_dir))
    out = {}
    for o in obj_ids:
        mesh = load_model(layout.model_path(models_dir, o))
        p, n = sample_surface(mesh, SURFACE_SAMPLES, seed=seed, return_normals=True)
        span = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
        voxel = float(np.clip(span / GRID_VOXELS_PER_DIAGONAL, *GRID_VOXEL_RANGE_MM))
        grid = NearestGrid(p, voxel, ICP_MAX_DIST_RANGE_MM[1] + voxel)
        out[o] = SurfaceModel(p, n, grid, half_turns(p, (infos or {}).get(o)) if ICP_HALF_TURNS else [])
    return out
