"""Pseudo-symmetries for the loss L_P: model-frame transforms under which an object looks nearly
the same (``--pseudo-symmetries auto|none|FILE.json``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dltpose.bop.fileio import load_json
from dltpose.bop.layout import model_path
from dltpose.bop.models import load_model
from dltpose.errors import BopFormatError
from dltpose.geometry.rotations import rotation_from_axis_angle
from dltpose.geometry.symmetry import detect_symmetries


def pseudo_symmetry_transforms(mode: str, dataset_dir: Path, specs: dict) -> dict[int, np.ndarray]:
    """Per object, (T, 4, 4) model-frame transforms (mm) that L_P may take the minimum over.

    ``none``: none (L_P then compares against the target itself). ``FILE.json``: ``{"OBJID":
    [[16 numbers row-wise], ...]}``. ``auto``: for objects without exact symmetries, the
    rotational symmetries that hold within 5 % of the diameter on average (a cup with a handle
    is pseudo-symmetric about its axis), continuous ones discretised into 12 steps."""
    out: dict[int, np.ndarray] = {}
    if mode == "none":
        return out
    if mode == "auto":
        for obj_id, spec in specs.items():
            if spec.symmetric:
                continue
            sym = detect_symmetries(load_model(model_path(dataset_dir / "models", obj_id)), tol=0.05, peak_tol=1.0,
                                    diameter_mm=spec.info.diameter_mm)
            Ts = [np.asarray(T, dtype=np.float64) for T in sym.discrete]
            for c in sym.continuous:
                a = np.asarray(c.axis, dtype=np.float64) / np.linalg.norm(c.axis)
                for k in range(1, 12):
                    T = np.eye(4)
                    T[:3, :3] = rotation_from_axis_angle(a * (2 * np.pi * k / 12))
                    T[:3, 3] = c.offset_mm - T[:3, :3] @ c.offset_mm
                    Ts.append(T)
            if Ts:
                out[obj_id] = np.stack(Ts)
        return out
    path = Path(mode)
    d = load_json(path)
    if not isinstance(d, dict):
        raise BopFormatError(path, None, 'expected {"OBJID": [[16 numbers], ...]}')
    for k, v in d.items():
        try:
            Ts = np.asarray(v, dtype=np.float64).reshape(-1, 4, 4)
        except (TypeError, ValueError):
            raise BopFormatError(path, f"'{k}'", "expected a list of 16-number lists (4x4 row-wise, mm)") from None
        out[int(k)] = Ts
    return out
