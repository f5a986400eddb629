"""Further ICP starting poses: the estimate turned by the half-turns that map the model's shape
approximately onto itself.

A pose estimate from few or coarse surface points is often wrong in one typical way: the object
is recognised but turned end over end (a paper cup upside down, a carton turned about its long
axis), because the two views differ only in details the network has not learnt. Depth alone then
tells them apart where ICP cannot: started from the wrong one, ICP stays there. So ICP also
starts from the estimate composed with 180-degree turns about the three axes of the model's
minimum-volume oriented bounding box (through its centre), and keeps the start that fits the
depth best (:func:`dltpose.pose.icp`'s ``alternatives``).

Turns that cannot give a different answer are left out: for an object with a continuous symmetry
(models_info ``symmetries_continuous``, the first one), a turn about the axis is the symmetry
itself and all turns about axes perpendicular to it are one turn up to the symmetry, so a single
turn remains, about the reference direction of :mod:`dltpose.geometry.canonical_pose` through the point of
the axis nearest the box centre; a turn that equals one of the listed ``symmetries_discrete``
(within 2 degrees and 2 mm: the box axes of a scanned model are only approximately its symmetry
axes) is equivalent to the estimate itself.

Frames and units: model frame, mm. A turn is ``(Q, c)``: the model point p goes to
``Q (p - c) + c``. A pose (R, t) maps model -> camera.
"""
from __future__ import annotations

import numpy as np

from dltpose.bop.models_info import ModelInfo
from dltpose.geometry.canonical_pose import reference_direction
from dltpose.geometry.shape import oriented_bounding_box
from dltpose.geometry.rotations import rotation_about, rotation_angle_deg


def half_turns(points_mm: np.ndarray, info: ModelInfo | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The turns ``[(Q (3, 3), c (3,) mm), ...]`` of the module docstring for a model given by
    surface points (M, 3) mm (model frame) and its models_info entry (None: no symmetries)."""
    box = oriented_bounding_box(np.asarray(points_mm, dtype=np.float64))
    if info is not None and info.symmetries_continuous:
        s = info.symmetries_continuous[0]
        a = np.asarray(s.axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        o = np.asarray(s.offset_mm, dtype=np.float64)
        centre = o + a * ((box.center - o) @ a)
        return [(rotation_about(reference_direction(a), np.pi), centre)]
    turns = []
    for k in range(3):
        Q = rotation_about(box.axes[:, k], np.pi)
        c = np.asarray(box.center, dtype=np.float64)
        if info is not None and any(_same_transform(Q, c - Q @ c, T) for T in info.symmetries_discrete):
            continue
        turns.append((Q, c))
    return turns


def turned_starts(R: np.ndarray, t_mm: np.ndarray, turns: list[tuple[np.ndarray, np.ndarray]]
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pose (R, t_mm) composed with each turn: ``R' = R Q``, ``t' = t + R (c - Q c)``, the
    pose that maps p to ``R (Q (p - c) + c) + t`` (the turned model placed by the estimate)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64).reshape(3)
    return [(R @ Q, t + R @ (c - Q @ c)) for Q, c in turns]


def _same_transform(Q: np.ndarray, d_mm: np.ndarray, T: np.ndarray) -> bool:
    T = np.asarray(T, dtype=np.float64)
    return bool(rotation_angle_deg(Q, T[:3, :3]) < 2.0 and np.linalg.norm(d_mm - T[:3, 3]) < 2.0)
