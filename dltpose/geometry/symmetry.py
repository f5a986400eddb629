"""Detect an object model's rotational symmetries from its mesh, in BOP's ``models_info`` form.

    from dltpose.geometry.symmetry import detect_symmetries
    sym = detect_symmetries(mesh)                 # mesh: dltpose.bop.Mesh in mm, model frame
    discrete, continuous = sym                    # or sym.discrete, sym.continuous

``discrete`` is a list of (4, 4) transforms ``T = [[R, c - R c], [0, 0, 0, 1]]`` (rotation R about
an axis through the point c, translation in mm, model frame) that map the model onto itself: the
whole finite symmetry group minus the identity (a box with three different sides: its three pi
rotations; a square prism: 90/180/270 degrees about its long axis and the four pi flips about the
perpendicular axes). ``continuous`` is a list of :class:`~dltpose.bop.models_info.ContinuousSymmetry`
(unit ``axis`` and a point ``offset_mm`` on it) for surfaces of revolution; such an object's discrete
list then holds at most one pi flip about an axis perpendicular to the revolution axis (a closed
cylinder has one, a cup has none), as BOP records them: BOP's tools compose every discrete
symmetry with every rotation about the continuous axis, so one flip stands for all of them.

Method
------
1. The surface is sampled twice (seeded, so the result is deterministic): a dense reference set
   with face normals (``n_dense``) and an independent probe set (``n_samples``).
2. Candidate axes are the axes of the minimum-volume oriented bounding box and the principal
   (inertia) axes of the surface; candidate centres the box centre and the area-weighted surface
   centroid (every symmetry fixes the centroid, and the box centre too when the box is unique).
3. A candidate rotation (R, t) is scored by a bidirectional Chamfer distance between the model
   surface S and the rotated surface R S + t: probe points are mapped forward (R p + t, compared
   with S) and backward (R^T (p - t), i.e. S compared with R S + t), and each one's distance to
   the dense reference set is taken point-to-plane (``|n . (x - q)|``, q its nearest reference
   sample): point-to-point distances between two samplings of the same surface average 0.3-0.45 %
   of the diameter even with 40000 samples, as much as a real scan's asymmetry, while
   point-to-plane ones are 0.01-0.05 %. ``max(point-to-plane, point-to-point - spacing)`` keeps
   points that land beside the surface (in a hole, past an edge) from looking close. Residuals
   are capped a few tolerances out (a far point's neighbour search is slow; no decision changes).
   Two statistics decide, both relative to the diameter:

   - ``chamfer``, the mean distance, at most ``tol`` (default 1 %);
   - ``peak``, its ``peak_quantile`` (99.5 %) quantile, at most ``peak_tol`` (default 3 %).

   The mean alone dilutes small asymmetric parts: a mug's handle (4 % of its area) leaves the
   mean at 0.47 % under any rotation about the mug's axis, but the peak at 19.9 %; the built-in
   juice carton's screw cap gives 0.12 % and 5.9 % under the pi rotation about its long axis.
   The quantile (not the maximum) ignores the last 0.5 % of points, so a scan's specks do not
   veto a symmetry; the price is that a feature covering less than about 0.5 % of the surface
   cannot break one. Why 1 % and 3 %: YCB-V's cracker box, a geometric box, deviates by
   0.52-0.65 % (mean) and 1.9-2.4 % (peak) under its three pi rotations (the cardboard bulges
   and the flaps are not square); the master chef can by 0.14 % / 0.57 % about its axis and
   0.31 % / 1.4 % under its end-over-end flip; exact CAD shapes by under 0.05 % / 0.8 % (sampling
   alone; the peak is largest for thin walls). 3 % also stays under 5 % of the diameter, BOP's
   strictest MSSD threshold: the surface of a pose that is off by an accepted near-symmetry lies
   closer to the true surface than the pose errors BOP already scores as correct.
4. Continuous symmetry about a line: rotations by 2pi/7, 4pi/5 and 6pi/11 all pass (an object
   that passes all three has a rotation group of order divisible by 7 x 5 x 11 = 385, i.e. it is
   a surface of revolution up to a deviation far below any tolerance). Once one axis is found,
   the other candidates are tested without refinement (only a sphere has a second one), and a pi
   flip about an axis perpendicular to the revolution axis, crossing it at the box centre's
   level, is looked for. Discrete symmetry about a line: the largest order n <= ``max_order``
   whose rotations by 2pi k / n all pass. The symmetries about one axis form a cyclic group C_m
   and 2pi/n passes exactly when n divides m, so n is only tried when all its divisors passed
   (an asymmetric axis costs five tests: 2, 3, 5, 7, 11); checking every k matters because a
   tolerance lets a nearly round shape pass single orders it lacks (a hexagonal prism passes
   2pi/7 but not 4pi/7).
5. Refinement for slightly misaligned scans: a failing candidate whose Chamfer distance is
   within ``refine_gate`` (3) times the tolerance is refined by trimmed point-to-plane ICP (the
   rigid transform that best maps the rotated probe onto the surface); the refined transform's
   axis and a point on it are read back, its angle is snapped to the candidate's exact angle,
   and the snapped rotation is scored again. The axis may not tilt by more than
   ``MAX_REFINE_TILT_DEG``, so refinement cannot slide into the identity. For a continuous
   candidate each test rotation is refined and the lines averaged.
6. The group: the per-axis rotations found are the generators, taken highest order first (then
   best fit), one per axis. Each one is kept only if, with those kept before, it spans a group
   whose every element passes: the generators are taken about one common centre (the
   least-squares fixed point of all of them), their products are formed (they give e.g. the pi
   flips about a square prism's diagonals or a cube's 3-fold rotations; a product's angle is
   snapped to 2pi k / n, rotations within ``SAME_ROTATION_DEG`` are one element), and a group
   that does not close (two flips about axes a few degrees apart give a small rotation) or has
   an element that fails the tolerances rejects the new generator. The result is always a group.

Caveats: geometry only. A texture can break a symmetry the shape has (YCB-V's cracker box is a
geometric box with three pi rotations, but its print tells them apart, so BOP lists none for it):
review the result for textured objects. Reflections are never returned (BOP lists rotations only).
A sphere comes out as continuous about three of the candidate axes, with no discrete list.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Iterator, Sequence

import numpy as np
from scipy.spatial import cKDTree

from dltpose.bop.models_info import ContinuousSymmetry
from dltpose.bop.ply import Mesh
from dltpose.geometry.rotations import axis_angle, rotation_about, rotation_angle_deg
from dltpose.geometry.shape import OrientedBox, max_pairwise_distance, oriented_bounding_box, sample_surface

# Defaults (fractions of the model diameter); see the module docstring for why.
DEFAULT_TOL = 0.01
DEFAULT_PEAK_TOL = 0.03
DEFAULT_PEAK_QUANTILE = 0.995
DEFAULT_MAX_ORDER = 12
# Rotation angles a surface of revolution must pass: not multiples of 2pi/n for any small n.
CONTINUOUS_TEST_ANGLES = (2.0 * np.pi / 7.0, 4.0 * np.pi / 5.0, 6.0 * np.pi / 11.0)
# Refinement may tilt a candidate axis by at most this much (a larger move is another candidate).
MAX_REFINE_TILT_DEG = 10.0
# Two axes closer than this are the same candidate; two rotations closer than this are the same
# group element (independently refined axes of a scan disagree by a fraction of a degree).
SAME_AXIS_DEG = 2.0
SAME_ROTATION_DEG = 3.0
# A symmetry group larger than this (the icosahedral group has 60) means the closure diverged.
MAX_GROUP_SIZE = 120


@dataclass
class Symmetries:
    """Detected symmetries in BOP's form (model frame, mm). Unpacks as ``discrete, continuous``.

    ``discrete``: (4, 4) transforms, identity excluded; ``continuous``: axes of revolution.
    ``discrete_deviation_mm`` / ``continuous_deviation_mm``: each one's (chamfer, peak) in mm
    (for a continuous axis, the worst over the test angles), to judge how exact it is."""
    discrete: list[np.ndarray] = field(default_factory=list)
    continuous: list[ContinuousSymmetry] = field(default_factory=list)
    discrete_deviation_mm: list[tuple[float, float]] = field(default_factory=list)
    continuous_deviation_mm: list[tuple[float, float]] = field(default_factory=list)

    def __iter__(self) -> Iterator:
        yield self.discrete
        yield self.continuous

    @property
    def is_symmetric(self) -> bool:
        return bool(self.discrete or self.continuous)


# ---------------------------------------------------------------------------------------------
# Rotation helpers (plain numpy; axes are unit (3,) vectors, points in mm, model frame)

def transform_about(axis: np.ndarray, angle: float, point: np.ndarray) -> np.ndarray:
    """(4, 4) BOP symmetry transform: rotation by ``angle`` about the line through ``point`` (mm)
    along ``axis``: ``[[R, c - R c], [0, 0, 0, 1]]``."""
    R = rotation_about(axis, angle)
    c = np.asarray(point, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c
    return T


def axis_point(R: np.ndarray, t: np.ndarray, axis: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The point on the rotation axis of ``x -> R x + t`` closest to ``near`` (mm).

    Solves ``(I - R) c = t`` for c in least squares; (I - R) is singular along the axis, and any
    translation along it (a screw motion) is dropped."""
    a = axis / np.linalg.norm(axis)
    t_perp = t - a * (a @ t)
    # Shift the unknown to d = c - near so that the minimum-norm solution is the closest point.
    d = np.linalg.lstsq(np.eye(3) - R, t_perp - (np.eye(3) - R) @ near, rcond=1e-6)[0]
    d -= a * (a @ d)
    return near + d


def _canonical_axis(a: np.ndarray) -> np.ndarray:
    """The unit axis with its largest-magnitude component positive (a line has two directions)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    return a if a[np.argmax(np.abs(a))] > 0 else -a


def _tilt_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) between two lines' directions, ignoring their sign."""
    return float(np.degrees(np.arccos(np.clip(abs(float(a @ b)), -1.0, 1.0))))


# ---------------------------------------------------------------------------------------------
# The sampled surface and the deviation of a candidate rotation

class _Surface:
    """The model surface as sampled for scoring: ``dense`` (M, 3) reference samples with unit
    ``normals`` (M, 3), an independent ``probe`` (N, 3), all mm in the model frame."""

    def __init__(self, mesh: Mesh, n_samples: int, n_dense: int, seed: int, diameter_mm: float | None):
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.dense, self.normals = sample_surface(mesh, n_dense, seed=seed, return_normals=True)
        self.probe = sample_surface(mesh, n_samples, seed=seed + 1)
        self.tree = cKDTree(self.dense)
        # Distance within which a probe point of the surface itself finds a reference sample
        # (95 %): the point-to-point part of a residual only counts beyond it.
        self.spacing = float(np.quantile(self.tree.query(self.probe)[0], 0.95))
        if diameter_mm is None:
            diameter_mm = max_pairwise_distance(self.vertices)
        self.diameter = float(diameter_mm)
        self.centroid = self.dense.mean(0)                     # area-weighted surface centroid
        # Residuals are capped here (mm): a nearest-neighbour search for a far point is slow,
        # and a cap above the peak tolerance changes no decision (set by detect_symmetries).
        self.cap = np.inf

    @cached_property
    def obb(self) -> OrientedBox:
        """The minimum-volume oriented bounding box of the vertices (see dltpose.geometry.shape)."""
        return oriented_bounding_box(self.vertices)

    @cached_property
    def principal_axes(self) -> np.ndarray:
        """(3, 3) principal axes of the surface samples as columns, by decreasing variance."""
        return np.linalg.eigh(np.cov((self.dense - self.centroid).T))[1][:, ::-1]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """(N,) distance (mm, at most ``cap``) of each point x (N, 3) to the sampled surface:
        ``max(point-to-plane, point-to-point - spacing)`` to its nearest reference sample."""
        d, j = self.tree.query(x, distance_upper_bound=self.cap)
        out = np.full(len(x), self.cap)
        near = np.isfinite(d)
        jn = j[near]
        plane = np.abs(np.einsum("ij,ij->i", x[near] - self.dense[jn], self.normals[jn]))
        out[near] = np.minimum(np.maximum(plane, d[near] - self.spacing), self.cap)
        return out

    def deviation(self, R: np.ndarray, t: np.ndarray, quantile: float) -> tuple[float, float]:
        """(chamfer, peak) in mm between the surface and its image under ``x -> R x + t``:
        the mean and the ``quantile`` quantile of the forward and backward residuals."""
        fwd = self.residuals(self.probe @ R.T + t)
        bwd = self.residuals((self.probe - t) @ R)        # R^T (p - t), row-wise
        r = np.concatenate([fwd, bwd])
        return float(r.mean()), float(np.quantile(r, quantile))

    def quick_chamfer(self, R: np.ndarray, t: np.ndarray, n: int = 400) -> float:
        """Forward-only mean residual (mm) of the first ``n`` probe points: a cheap first look
        that rejects most wrong candidates before the full score."""
        return float(self.residuals(self.probe[:n] @ R.T + t).mean())

    def icp(self, R: np.ndarray, t: np.ndarray, iters: int = 15, n: int = 1000) -> tuple[np.ndarray, np.ndarray]:
        """Refine ``x -> R x + t`` so that it maps (the first ``n`` points of) the probe onto
        the surface: trimmed point-to-plane ICP, linearised about the surface centroid (so rotation
        and translation steps are on comparable scales), Levenberg-damped (a surface of
        revolution leaves the rotation about its axis free; damping keeps that step small)."""
        c0 = self.centroid
        probe = self.probe[:n]
        R, t = R.copy(), t.copy()
        for _ in range(iters):
            x = probe @ R.T + t
            d, j = self.tree.query(x, distance_upper_bound=self.cap)
            near = np.isfinite(d)
            x, d, j = x[near], d[near], j[near]
            n_ = self.normals[j]
            r = np.einsum("ij,ij->i", x - self.dense[j], n_)
            # Trim: points far off (an asymmetric handle, a cap) would drag the fit.
            scale = max(3.0 * 1.4826 * float(np.median(np.abs(r))) if len(r) else 0.0, self.spacing)
            keep = (np.abs(r) < scale) & (d < scale + self.spacing)
            if keep.sum() < 20:
                break
            J = np.hstack([np.cross(x[keep] - c0, n_[keep]), n_[keep]])   # d r / d(omega, delta)
            A = J.T @ J
            A += 1e-3 * np.diag(np.diag(A)) + 1e-12 * np.trace(A) * np.eye(6)
            step = np.linalg.solve(A, -J.T @ r[keep])
            w = float(np.linalg.norm(step[:3]))
            dR = rotation_about(step[:3], w) if w > 0 else np.eye(3)
            R, t = dR @ R, dR @ (t - c0) + c0 + step[3:]      # x' = dR (x - c0) + c0 + delta
            if w < 1e-6 and np.linalg.norm(step[3:]) < 1e-5 * self.diameter:
                break
        return R, t


# ---------------------------------------------------------------------------------------------
# Candidate tests

@dataclass
class _Params:
    tol_mm: float
    peak_tol_mm: float
    quantile: float
    refine: bool
    refine_gate: float

    def passes(self, dev: tuple[float, float]) -> bool:
        return dev[0] <= self.tol_mm and dev[1] <= self.peak_tol_mm


def _refined_line(s: _Surface, axis: np.ndarray, angle: float, point: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """ICP-refine the rotation by ``angle`` about (``axis``, ``point``) and read back its line
    (axis signed like ``axis``, the point closest to ``point``); None if it tilted too far."""
    R = rotation_about(axis, angle)
    R2, t2 = s.icp(R, point - R @ point)
    a2, _ = axis_angle(R2)
    a2 = a2 if a2 @ axis >= 0 else -a2
    if _tilt_deg(a2, axis) > MAX_REFINE_TILT_DEG:
        return None
    return a2, axis_point(R2, t2, a2, point)


def _best_centre(p: _Params, scored: Sequence[tuple[tuple[float, float], np.ndarray]], gate: float):
    """Of (deviation, centre) pairs: the passing one with the least Chamfer distance, else the
    one with the least Chamfer distance within ``gate`` (to refine), else None."""
    passing = [sc for sc in scored if p.passes(sc[0])]
    near = passing or [sc for sc in scored if sc[0][0] <= gate]
    return min(near, key=lambda sc: sc[0][0]) if near else None


def _try_rotation(s: _Surface, p: _Params, axis: np.ndarray, angle: float, centres: Sequence[np.ndarray],
                  constrain=None) -> tuple[np.ndarray, np.ndarray, tuple[float, float]] | None:
    """Test the rotation by ``angle`` about ``axis`` through each of ``centres``; refine the best
    one when it nearly passes. Returns (axis, point, deviation) of a passing rotation, or None.
    ``constrain(axis, point) -> (axis, point)`` adjusts a refined line (e.g. keeps a flip
    perpendicular to a revolution axis)."""
    R = rotation_about(axis, angle)
    gate = p.refine_gate * p.tol_mm
    scored = [(s.deviation(R, c - R @ c, p.quantile), c) for c in centres
              if s.quick_chamfer(R, c - R @ c) <= gate]
    best = _best_centre(p, scored, gate)
    if best is not None and p.passes(best[0]):
        return axis, best[1], best[0]
    if not p.refine or best is None:
        return None
    line = _refined_line(s, axis, angle, best[1])
    if line is None:
        return None
    a2, c2 = constrain(*line) if constrain is not None else line
    R3 = rotation_about(a2, angle)                 # snapped back to the exact angle
    dev3 = s.deviation(R3, c2 - R3 @ c2, p.quantile)
    return (a2, c2, dev3) if p.passes(dev3) else None


def _worst(devs: Sequence[tuple[float, float]]) -> tuple[float, float]:
    return max(d[0] for d in devs), max(d[1] for d in devs)


def _try_continuous(s: _Surface, p: _Params, axis: np.ndarray, centres: Sequence[np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray, tuple[float, float]] | None:
    """Test invariance to every rotation about ``axis`` through one of ``centres`` by the test
    angles; refine the line when they nearly pass. Returns (axis, point, worst deviation)."""
    gate = p.refine_gate * p.tol_mm

    def devs_about(a: np.ndarray, c: np.ndarray) -> list[tuple[float, float]] | None:
        rots = [rotation_about(a, ang) for ang in CONTINUOUS_TEST_ANGLES]
        if any(s.quick_chamfer(R, c - R @ c) > gate for R in rots):
            return None
        return [s.deviation(R, c - R @ c, p.quantile) for R in rots]

    scored = [(_worst(devs), c) for c, devs in ((c, devs_about(axis, c)) for c in centres) if devs is not None]
    best = _best_centre(p, scored, gate)
    if best is not None and p.passes(best[0]):
        return axis, best[1], best[0]
    if not p.refine or best is None:
        return None
    # Refine each test rotation separately; each gives an estimate of the line. Their mean is
    # the refined axis (the rotation about the axis itself is free and does not matter).
    lines = [_refined_line(s, axis, ang, best[1]) for ang in CONTINUOUS_TEST_ANGLES]
    if any(line is None for line in lines):
        return None
    a = np.mean([line[0] for line in lines], axis=0)
    a /= np.linalg.norm(a)
    c = np.mean([line[1] for line in lines], axis=0)
    c = c + a * (a @ (best[1] - c))                # the line's point level with the candidate's
    devs = devs_about(a, c)
    return (a, c, _worst(devs)) if devs is not None and all(p.passes(d) for d in devs) else None


def _axis_order(s: _Surface, p: _Params, axis: np.ndarray, centres: Sequence[np.ndarray], max_order: int
                ) -> tuple[np.ndarray, np.ndarray, int, tuple[float, float]] | None:
    """The highest order n <= ``max_order`` of a rotation symmetry about ``axis`` (through one
    of ``centres``) as (refined axis, point, n, worst deviation), or None.

    The symmetries about one axis form a cyclic group C_m, and 2pi/n passes exactly when n
    divides m: so n is tested only when every divisor of n passed (after 2 and 3 fail, only the
    primes 5, 7, 11 are left), each test starting from the line the previous pass refined. A
    tolerance can let a shape pass orders it does not have (a hexagonal prism, nearly round,
    passes 2pi/7), so the order returned is the highest n whose every multiple 2pi k / n passes."""
    passed: dict[int, tuple[np.ndarray, np.ndarray, tuple[float, float]]] = {}
    line = None
    for n in range(2, max_order + 1):
        if not all(d in passed for d in range(2, n) if n % d == 0):
            continue
        start_axis, start_centres = (line[0], [line[1], *centres]) if line else (axis, centres)
        hit = _try_rotation(s, p, start_axis, 2.0 * np.pi / n, start_centres)
        if hit is not None:
            passed[n] = hit
            line = hit[:2]
    for n in sorted(passed, reverse=True):
        a, c, dev = passed[n]
        devs = [dev]
        for k in range(2, n):
            R = rotation_about(a, 2.0 * np.pi * k / n)
            devs.append(s.deviation(R, c - R @ c, p.quantile))
            if not p.passes(devs[-1]):
                break
        else:
            return a, c, n, _worst(devs)
    return None


def _candidate_axes(s: _Surface) -> list[np.ndarray]:
    """OBB axes then principal axes, without near-duplicates (unit (3,) vectors)."""
    out: list[np.ndarray] = []
    for a in list(s.obb.axes.T) + list(s.principal_axes.T):
        a = _canonical_axis(a)
        if all(_tilt_deg(a, b) > SAME_AXIS_DEG for b in out):
            out.append(a)
    return out


def _candidate_centres(s: _Surface) -> list[np.ndarray]:
    c = [s.obb.center]
    if np.linalg.norm(s.centroid - s.obb.center) > 1e-6 * s.diameter:
        c.append(s.centroid)
    return c


# ---------------------------------------------------------------------------------------------
# Group assembly

def _common_centre(rotations: Sequence[np.ndarray], translations: Sequence[np.ndarray], near: np.ndarray
                   ) -> np.ndarray:
    """The point c (mm) that all rotations fix best: least squares of ``(I - R_i) c = t_i``;
    along directions no rotation constrains (a single axis), the point closest to ``near``."""
    A = np.vstack([np.eye(3) - R for R in rotations])
    b = np.concatenate([t - (np.eye(3) - R) @ near for R, t in zip(rotations, translations)])
    return near + np.linalg.lstsq(A, b, rcond=1e-6)[0]


def _snap_rotation(R: np.ndarray, max_order: int) -> np.ndarray:
    """``R`` with its angle snapped to the nearest 2pi k / n (n <= max_order) when one is within
    ``SAME_ROTATION_DEG`` (products of refined generators are off by a fraction of a degree)."""
    a, ang = axis_angle(R)
    best = None
    for n in range(1, max_order + 1):
        snapped = 2.0 * np.pi * round(ang * n / (2.0 * np.pi)) / n
        err = abs(snapped - ang)
        if np.degrees(err) <= SAME_ROTATION_DEG and (best is None or err < best[0] - 1e-12):
            best = (err, snapped)
    return rotation_about(a, best[1]) if best is not None else R


def _close_group(generators: Sequence[np.ndarray], max_order: int) -> list[np.ndarray] | None:
    """All products of the generator rotations (3, 3), identity first, near-duplicates merged;
    None when the generators are inconsistent: a product is a rotation by less than the
    smallest angle of a group of order <= ``max_order`` (e.g. two pi flips about axes 4 degrees
    apart give a 8 degree rotation), or the products do not close within ``MAX_GROUP_SIZE``."""
    elements = [np.eye(3)]
    min_angle = 360.0 / max_order - SAME_ROTATION_DEG

    def add(R: np.ndarray) -> bool | None:
        if any(rotation_angle_deg(R, E) < SAME_ROTATION_DEG for E in elements):
            return False
        if np.degrees(axis_angle(R)[1]) < min_angle:
            return None
        elements.append(R)
        return True

    frontier = [np.eye(3)]
    while frontier:
        new = []
        for E in frontier:
            for g in generators:
                P = _snap_rotation(g @ E, max_order)
                added = add(P)
                if added is None:
                    return None
                if added:
                    new.append(P)
        if len(elements) > MAX_GROUP_SIZE:
            return None
        frontier = new
    return elements


# ---------------------------------------------------------------------------------------------

def detect_symmetries(mesh: Mesh, *, tol: float = DEFAULT_TOL, peak_tol: float = DEFAULT_PEAK_TOL,
                      peak_quantile: float = DEFAULT_PEAK_QUANTILE, max_order: int = DEFAULT_MAX_ORDER,
                      n_samples: int = 4000, n_dense: int = 40000, seed: int = 0, refine: bool = True,
                      refine_gate: float = 3.0, diameter_mm: float | None = None) -> Symmetries:
    """Detect the rotational symmetries of ``mesh`` (vertices in mm, model frame).

    Args:
        mesh: the object model (any triangle mesh; need not be watertight).
        tol: largest accepted Chamfer distance (mean surface deviation) as a fraction of the
            diameter (default 0.01 = 1 %).
        peak_tol: largest accepted ``peak_quantile`` quantile of the surface deviation as a
            fraction of the diameter (default 0.03 = 3 %); catches small asymmetric parts.
        peak_quantile: which quantile is the "peak" (default 0.995).
        max_order: highest order n of a discrete rotation 2pi/n looked for (default 12).
        n_samples, n_dense: probe and reference surface samples (more: slower, finer).
        seed: sampling seed (the result is deterministic in it).
        refine: refine nearly passing candidates by ICP (for scans whose box or principal axes
            are slightly off the symmetry axis).
        refine_gate: refine a candidate only if its Chamfer distance is within this many times
            the tolerance.
        diameter_mm: the model diameter if known (else computed from the vertices).

    Returns:
        :class:`Symmetries` (unpacks as ``discrete, continuous``): discrete (4, 4) transforms
        ``[[R, c - R c], [0, 0, 0, 1]]`` (t in mm, identity excluded) and continuous axes (unit
        axis with its largest component positive, offset = the point of the axis closest to the
        model origin, mm). See the module docstring for the method.
    """
    s = _Surface(mesh, n_samples, n_dense, seed, diameter_mm)
    p = _Params(tol * s.diameter, peak_tol * s.diameter, peak_quantile, refine, refine_gate)
    s.cap = 3.0 * max(p.peak_tol_mm, p.refine_gate * p.tol_mm) + s.spacing
    axes, centres = _candidate_axes(s), _candidate_centres(s)

    # Continuous symmetries (surfaces of revolution).
    cont: list[tuple[np.ndarray, np.ndarray, tuple[float, float]]] = []
    for a in axes:
        if any(_tilt_deg(a, b) < MAX_REFINE_TILT_DEG for b, _, _ in cont):
            continue
        # Once one axis is found, another one only exists for a sphere: a raw test suffices.
        found = _try_continuous(s, p if not cont else replace(p, refine=False), a, centres)
        if found is not None:
            cont.append(found)
        if len(cont) == 3:                       # a sphere: three axes are plenty
            break
    if cont:
        result = Symmetries()
        for a, c, dev in cont:
            a = _canonical_axis(a)
            offset = c - a * (a @ c)             # the axis' point closest to the model origin
            result.continuous.append(ContinuousSymmetry(_clean(a), _clean(offset)))
            result.continuous_deviation_mm.append(dev)
        if len(cont) == 1:                       # (two or more axes: a sphere; no flips then)
            flip = _find_flip(s, p, axes, *cont[0][:2])
            if flip is not None:
                b, c, dev = flip
                result.discrete.append(_clean(transform_about(_canonical_axis(b), np.pi, c)))
                result.discrete_deviation_mm.append(dev)
        return result

    # Discrete symmetries: the highest order about each candidate axis. Generators are taken
    # highest order first, then best fit; one about an axis already taken is a duplicate.
    found = [hit for hit in (_axis_order(s, p, a, centres, max_order) for a in axes) if hit is not None]
    found.sort(key=lambda h: (-h[2], h[3][0]))
    gens: list[tuple[np.ndarray, np.ndarray]] = []           # (R, t)
    taken: list[np.ndarray] = []
    result = Symmetries()
    for a, c, n, _ in found:
        if any(_tilt_deg(a, b) < MAX_REFINE_TILT_DEG for b in taken):
            continue
        R = rotation_about(a, 2.0 * np.pi / n)
        trial = gens + [(R, c - R @ c)]
        group = _element_group(s, p, trial, max_order)
        if group is None:
            continue                             # inconsistent with the generators taken so far
        gens, result = trial, group
        taken.append(a)
    return result


def _element_group(s: _Surface, p: _Params, gens: Sequence[tuple[np.ndarray, np.ndarray]], max_order: int
                   ) -> Symmetries | None:
    """The group the generators (R, t) span, about their common centre, as Symmetries sorted by
    angle; None if the group does not close or one of its elements fails the tolerances."""
    centre = _common_centre([R for R, _ in gens], [t for _, t in gens], s.centroid)
    elements = _close_group([R for R, _ in gens], max_order)
    if elements is None:
        return None
    out = Symmetries()
    for R in sorted(elements[1:], key=_element_order):
        dev = s.deviation(R, centre - R @ centre, p.quantile)
        if not p.passes(dev):
            return None
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre - R @ centre
        out.discrete.append(_clean(T))
        out.discrete_deviation_mm.append(dev)
    return out


def _clean(x: np.ndarray) -> np.ndarray:
    """Round away float noise (1e-17 for an exact 0, -0.0) so that written files read cleanly."""
    return np.round(np.asarray(x, dtype=np.float64), 12) + 0.0


def _element_order(R: np.ndarray) -> tuple:
    """Sort key for group elements: angle in [0, 2pi) about the canonical axis, then the axis."""
    a, ang = axis_angle(R)
    ca = _canonical_axis(a)
    if ca @ a < 0:
        ang = 2.0 * np.pi - ang                 # the same rotation, seen about the opposite axis
    return (round(ang, 6),) + tuple(np.round(ca, 6))


def _find_flip(s: _Surface, p: _Params, axes: Sequence[np.ndarray], a: np.ndarray, c: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, tuple[float, float]] | None:
    """A pi rotation about an axis perpendicular to the revolution axis (``a``, ``c``) that maps
    the model onto itself, as (axis, point on both axes, deviation), or None. The flip axis
    crosses the revolution axis at the level of the box centre (refined by ICP if needed)."""
    a = a / np.linalg.norm(a)
    level = c + a * (a @ (s.obb.center - c))

    def constrain(b: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Keep the flip axis perpendicular to the revolution axis and crossing it, where the
        # refined flip line passes closest to the revolution axis (with b perpendicular to a,
        # that is at a.(q - level) along the revolution axis).
        b = b - a * (a @ b)
        b /= np.linalg.norm(b)
        return b, level + a * (a @ (q - level))

    # Any perpendicular direction works for a surface of revolution; try the candidate axes
    # first (they are exact for CAD models), then one made up.
    tried = [b - a * (a @ b) for b in axes] + [np.cross(a, [1.0, 0.0, 0.0]), np.cross(a, [0.0, 1.0, 0.0])]
    tried = [b / np.linalg.norm(b) for b in tried if np.linalg.norm(b) > 0.3][:2]
    for b in tried:
        hit = _try_rotation(s, p, b, np.pi, [level], constrain)
        if hit is not None:
            return hit
    return None


def surface_deviation(mesh: Mesh, T: np.ndarray, n_samples: int = 4000, n_dense: int = 40000, seed: int = 0,
                      quantile: float = DEFAULT_PEAK_QUANTILE) -> tuple[float, float]:
    """(chamfer, peak) in mm between ``mesh`` and its image under the (4, 4) transform ``T``
    (t in mm, model frame), measured as :func:`detect_symmetries` does; e.g. to check a
    symmetry from BOP's models_info against a model."""
    s = _Surface(mesh, n_samples, n_dense, seed, diameter_mm=1.0)
    T = np.asarray(T, dtype=np.float64)
    return s.deviation(T[:3, :3], T[:3, 3], quantile)
