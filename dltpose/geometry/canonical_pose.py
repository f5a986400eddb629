"""Canonical ground-truth poses for symmetric objects, so that dense targets are a function of
what the camera sees. :func:`target_pose` is the one target transform of the project: the training
samples, ``dltpose.infer --oracle-radial``, the analysis command and the tests all take the pose
their radial and NOCS targets are computed in from it.

A symmetric object looks the same under every pose ``T . S`` with ``S`` in its symmetry group
(BOP ``models_info``: ``symmetries_discrete`` (4, 4) transforms, ``symmetries_continuous`` axes).
Its radial and NOCS maps do not: computed from the recorded pose they depend on which twin was
recorded, which no image shows. A network trained on them learns an average of the twins' maps,
and the DLT of averaged (or of some channels swapped) distances is no surface point. We therefore
train on one representative of each view's equivalence class, chosen by a rule that every twin
of the view gives the same answer to:

* **Continuous symmetry** (an axis ``a`` through ``offset``): the rotation ``phi`` about the axis
  that puts the camera centre, expressed in the model frame, in the fixed half-plane spanned by the
  axis and a reference direction ``u`` perpendicular to it (on the ``+u`` side)
  (:func:`canonical_pose`). ``u`` is the model-frame basis vector least aligned with the axis, made
  perpendicular to it (for the z axis: +x). With several continuous symmetries (a sphere) only the
  first is used.
* **Discrete group** (``symmetries_discrete`` closed under composition, :func:`close_group`): the
  element ``S`` whose rotated pose ``R R_S`` is nearest to the camera frame's axes, i.e. maximises
  ``trace(R R_S)`` (:func:`canonical_discrete`). The twins ``R S'`` of a view have the same set
  ``{R S' S}`` of candidates, hence the same choice.
* **Both** (a can: an axis and a flip across it): the discrete elements that keep the axis are
  rotations about it, absorbed by the continuous part; one flip represents the others
  (:func:`symmetry_group`). Each representative ``D`` gives the canonical pose of ``R D``, and the
  one with the largest trace is kept.

The chosen pose occupies exactly the same camera-frame surface as the recorded one, so the DLT
recovers points in its frame and the estimated pose is equivalent to the recorded pose under the
symmetry, as BOP's symmetric errors (MSSD, MSPD, VSD) require. Keypoints need no structure for
this: any N_k >= 4 non-coplanar keypoints give consistent targets. The choice is discontinuous
where two candidates tie (a set of poses of measure zero); there twins may differ by round-off.

Frames: poses map model -> camera, ``R`` (3, 3), ``t_mm`` (3,) mm, OpenCV camera (centre at the
origin). A symmetry ``S = [[R_S, t_S], [0, 1]]`` maps model points to model points (mm); the pose
``T . S`` maps ``p`` to ``R (R_S p + t_S) + t``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dltpose.bop.models_info import ModelInfo
from dltpose.errors import DltposeError
from dltpose.geometry.rotations import orthonormalise, rotation_about, rotation_angle_deg

#: Two group elements are one when their rotations differ by less than this (degrees) and their
#: translations by less than ``SAME_ELEMENT_MM_FRACTION`` of the diameter: models_info files hold
#: rounded values, so products of listed elements land beside, not on, other listed elements.
SAME_ELEMENT_DEG = 1.0
SAME_ELEMENT_MM_FRACTION = 0.01
#: A discrete symmetry keeps (or reverses) a continuous axis when R_S a . a > cos of this (degrees).
AXIS_TOL_DEG = 1.0
#: Closing a group larger than this means the listed symmetries are inconsistent (the icosahedral
#: group, the largest finite rotation group but for the cyclic and dihedral ones, has 60 elements).
MAX_GROUP_SIZE = 240


class SymmetryGroupError(DltposeError, ValueError):
    """models_info's symmetries do not form a group (or do not fit their continuous axis)."""


def reference_direction(axis: np.ndarray) -> np.ndarray:
    """Unit vector (3,) perpendicular to ``axis``: the basis vector least aligned with it,
    with its component along the axis removed (lowest index on ties)."""
    a = _unit(axis)
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = e - (e @ a) * a
    return u / np.linalg.norm(u)


def canonical_angle(R: np.ndarray, t_mm: np.ndarray, axis: np.ndarray, offset_mm: np.ndarray) -> float:
    """The rotation ``phi`` (rad) about the symmetry axis that takes the recorded pose to the
    canonical one (see the module docstring); 0 when the camera centre lies on the axis."""
    a = _unit(axis)
    R = np.asarray(R, dtype=np.float64)
    c = -R.T @ np.asarray(t_mm, dtype=np.float64).reshape(3)          # camera centre, model frame
    d = c - np.asarray(offset_mm, dtype=np.float64).reshape(3)
    d_perp = d - (d @ a) * a
    if np.linalg.norm(d_perp) < 1e-9 * max(1.0, np.linalg.norm(d)):
        return 0.0
    u = reference_direction(a)
    # signed angle from u to d_perp about a
    return float(np.arctan2(np.cross(u, d_perp) @ a, u @ d_perp))


def canonical_pose(R: np.ndarray, t_mm: np.ndarray, axis: np.ndarray, offset_mm: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(R', t'_mm): the recorded pose composed with the symmetry ``S(phi)``, ``phi`` from
    :func:`canonical_angle`. ``S(phi)`` maps a model point p to ``Q (p - o) + o`` (Q the rotation,
    o the offset); the returned pose maps p to ``R S(phi) p + t``, so ``R' = R Q`` and
    ``t' = t + R (o - Q o)``. The model occupies exactly the same camera-frame surface under both."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64).reshape(3)
    o = np.asarray(offset_mm, dtype=np.float64).reshape(3)
    Q = rotation_about(axis, canonical_angle(R, t, axis, o))
    return R @ Q, t + R @ (o - Q @ o)


@dataclass(frozen=True)
class SymmetryGroup:
    """An object's symmetries as :func:`target_pose` uses them (model frame, mm).

    ``transforms`` (G, 4, 4): the discrete elements, identity first; with a continuous axis only
    one representative per class of rotations about it (the identity, and a flip across the axis
    when there is one). ``axis`` (3,) unit and ``offset_mm`` (3,): the first continuous symmetry,
    or None."""
    transforms: np.ndarray
    axis: np.ndarray | None = None
    offset_mm: np.ndarray | None = None

    @property
    def trivial(self) -> bool:
        """True when the object has no symmetry (targets use the recorded pose)."""
        return self.axis is None and len(self.transforms) == 1


def _same_element(A: np.ndarray, B: np.ndarray, tol_mm: float) -> bool:
    return (rotation_angle_deg(A[:3, :3], B[:3, :3]) < SAME_ELEMENT_DEG
            and float(np.linalg.norm(A[:3, 3] - B[:3, 3])) < tol_mm)


def close_group(transforms, tol_mm: float, max_size: int = MAX_GROUP_SIZE) -> np.ndarray:
    """The group (G, 4, 4) generated by ``transforms`` (each (4, 4), rotation part snapped to the
    nearest rotation), identity first, then the given elements in their order (duplicates
    dropped), then their products. Elements within ``SAME_ELEMENT_DEG`` and ``tol_mm`` (mm) of
    one already found are that one. Raises :class:`SymmetryGroupError` when the closure exceeds
    ``max_size`` elements (symmetries that do not close, e.g. two flips about axes a few degrees
    apart)."""
    elems = [np.eye(4)]

    def add(T: np.ndarray) -> bool:
        if any(_same_element(E, T, tol_mm) for E in elems):
            return False
        if len(elems) >= max_size:
            raise SymmetryGroupError(f"the symmetries do not close into a group of at most {max_size} elements "
                                     f"(are two of them about nearly, but not exactly, the same axis?)")
        elems.append(T)
        return True

    for T in transforms:
        T = np.array(T, dtype=np.float64).reshape(4, 4)
        T[:3, :3] = orthonormalise(T[:3, :3])
        T[3] = (0.0, 0.0, 0.0, 1.0)
        add(T)
    grew = True
    while grew:
        grew = False
        for A in list(elems):
            for B in list(elems):
                grew |= add(A @ B)
    return np.stack(elems)


def symmetry_group(info: ModelInfo) -> SymmetryGroup:
    """The :class:`SymmetryGroup` of one object's models_info entry (see the module docstring).

    Raises :class:`SymmetryGroupError` when the discrete symmetries do not close into a group, or,
    with a continuous axis, when one of them neither keeps nor reverses that axis."""
    tol_mm = SAME_ELEMENT_MM_FRACTION * float(info.diameter_mm)
    disc = [np.asarray(T, dtype=np.float64).reshape(4, 4) for T in info.symmetries_discrete]
    if not info.symmetries_continuous:
        return SymmetryGroup(close_group(disc, tol_mm))
    c = info.symmetries_continuous[0]
    a = _unit(c.axis)
    cos_tol = float(np.cos(np.radians(AXIS_TOL_DEG)))
    flips = []
    for j, T in enumerate(disc):
        along = float(T[:3, :3] @ a @ a)
        if along < -cos_tol:
            flips.append(T)
        elif along < cos_tol:
            raise SymmetryGroupError(f"symmetries_discrete[{j}] turns the continuous symmetry axis {a.tolist()} "
                                     f"to another direction (R a . a = {along:.3f}, expected +1 or -1)")
    reps = close_group(flips[:1], tol_mm)
    return SymmetryGroup(reps, a, np.asarray(c.offset_mm, dtype=np.float64).reshape(3))


def compose(R: np.ndarray, t_mm: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``T . S`` (model -> camera): ``(R R_S, R t_S + t)`` for a symmetry S (4, 4), mm."""
    R = np.asarray(R, dtype=np.float64)
    return R @ S[:3, :3], R @ S[:3, 3] + np.asarray(t_mm, dtype=np.float64).reshape(3)


def canonical_discrete(R: np.ndarray, t_mm: np.ndarray, transforms: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """(R', t'_mm, index): the pose ``T . S`` for the element S of ``transforms`` (G, 4, 4) that
    maximises ``trace(R R_S)`` (the lowest index on an exact tie)."""
    R = np.asarray(R, dtype=np.float64)
    score = np.einsum("ij,gji->g", R, transforms[:, :3, :3])
    k = int(np.argmax(score))
    R2, t2 = compose(R, t_mm, transforms[k])
    return R2, t2, k


_groups: dict[bytes, SymmetryGroup] = {}


def _group_of(info: ModelInfo) -> SymmetryGroup:
    """:func:`symmetry_group`, computed once per distinct set of symmetries."""
    parts = [np.float64(info.diameter_mm).tobytes()]
    parts += [np.asarray(T, dtype=np.float64).tobytes() for T in info.symmetries_discrete]
    parts += [b"c" + np.asarray(c.axis, np.float64).tobytes() + np.asarray(c.offset_mm, np.float64).tobytes()
              for c in info.symmetries_continuous]
    key = b"|".join(parts)
    g = _groups.get(key)
    if g is None:
        g = _groups[key] = symmetry_group(info)
    return g


def target_pose(info: ModelInfo, R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose an object's dense targets are computed in (the module docstring's rule) for the
    recorded pose (R, t_mm), from the symmetries ``info`` (models_info) lists; (R, t_mm) itself
    (float64) for an object without symmetries. Model -> camera, mm."""
    g = _group_of(info)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64).reshape(3)
    if g.trivial:
        return R, t
    if g.axis is None:
        R2, t2, _ = canonical_discrete(R, t, g.transforms)
        return R2, t2
    cands = [canonical_pose(*compose(R, t, D), g.axis, g.offset_mm) for D in g.transforms]
    k = int(np.argmax([np.trace(Rc) for Rc, _ in cands]))
    return cands[k]


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"symmetry axis must be non-zero, got {v.tolist()}")
    return v / n
