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
from dltpose.errors import DatasetNotFoundError
from dltpose.geometry.shape import sample_surface
from dltpose.infer.settings import (GRID_VOXEL_RANGE_MM, GRID_VOXELS_PER_DIAGONAL, ICP_HALF_TURNS, ICP_MAX_DIST_RANGE_MM,
                                    SURFACE_SAMPLES)
from dltpose.learn.checkpoint import load_checkpoint
from dltpose.learn.model_card import ModelCard
from dltpose.learn.network import build_network
from dltpose.pose.icp_starts import half_turns
from dltpose.pose.nearest_grid import NearestGrid



@dataclass
class PoseModel:
    """One trained network and the objects it serves (from ``RUN/models/NAME``)."""
    name: str
    net: torch.nn.Module
    obj_ids: list[int]
    crop_size: int
    pad: float
    keypoints_mm: dict[int, np.ndarray]
    diameter_mm: dict[int, float]

    def obj_index(self, obj_id: int) -> int:
        return self.obj_ids.index(obj_id)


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
        pm = PoseModel(f.name, net, list(card.obj_ids), card.crop_size, card.pad,
                       {o: c.keypoints_mm for o, c in card.objects.items()},
                       {o: c.diameter_mm for o, c in card.objects.items()})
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
