"""Physics placement: drop the scene's dynamic objects into the bin (or room) with Blender's
rigid-body world (Bullet) and replace their drop poses by the settled ones.

``settle(scene)`` builds one temporary Blender scene, steps it frame by frame until every body
has come to rest (or the time limit), writes each dynamic object's settled pose back into
``scene.objects`` and **removes every dynamic object that left the region**
(``scene.bounds_mm``: over a bin wall, through the floor) or was still falling when time ran
out, so that no such object is ever written as ground truth. What happened is returned as a
:class:`PhysicsReport` and summarised in ``scene.physics``. If every target was removed,
:class:`PhysicsError` is raised (naming the scene) and the scene is left untouched.

Units and frames
----------------
* The API is in **millimetres**, like the rest of the project: ``SceneObject.pose`` is the 4x4
  model -> world transform with its translation in mm, meshes are in mm in the model frame, the
  world frame has z up and the (bin's) floor top at z = 0.
* Blender works in **metres** (gravity 9.81 m/s^2; Bullet's tolerances are tuned for metre-sized
  worlds), so every length crosses the boundary through :mod:`datagen.blender_io`: mesh vertices
  and pose translations are multiplied by 1e-3 on the way in (:func:`~datagen.blender_io.to_blender`,
  :func:`~datagen.blender_io.new_mesh`), the settled translations by 1e3 on the way out
  (:func:`~datagen.blender_io.from_blender`), and the collision margin likewise (``M_PER_MM``).
  Nothing else is scaled (rotations are unitless, masses kg, times s).
* Each Blender object's mesh holds the body's collision points **in the model frame**, its
  origin is the model frame's origin and its scale is 1. A body that collides as convex parts
  (:mod:`datagen.convex_parts`) is a ``COMPOUND`` parent with an empty mesh and one child object
  per part, parented with an identity local transform, so each child's mesh is also in the model
  frame; only the parent is a Bullet body. Blender's rigid bodies rotate about the
  object origin (Blender has no centre-of-mass offset: the body's centre of mass *is* the
  origin; for BOP models, the bounding-box centre) and write the body's transform into
  ``matrix_world``, so the evaluated ``matrix_world`` after stepping **is** the model -> world
  pose. Where the mesh's own centre of mass lies changes how a body tumbles, never the reported
  pose.

Determinism
-----------
Every call builds a fresh Blender scene with a fresh rigid-body world, adds the bodies in
``scene.objects`` order, steps at a fixed rate and deletes every datablock it created at the end
(also on error), so the same scene gives bit-identical settled poses in any call and in a fresh
process (convex parts come from a seeded, single-threaded CoACD run, cached on disk:
:mod:`datagen.convex_parts`). It does not reset Blender (``read_factory_settings`` would also wipe a Blender renderer
living in the same process) and never touches the active scene or any datablock it did not
create; deleting its own keeps memory bounded over hundreds of calls.

``bpy`` is imported lazily (inside :func:`settle`): importing it takes seconds.
"""
from __future__ import annotations

import hashlib
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from datagen import convex_parts
from datagen.blender_io import M_PER_MM, from_blender, new_mesh, to_blender
from datagen.scene import Scene, SceneObject
from dltpose.errors import DltposeError

HULL_TOLERANCE_MM = 1.0   # collision hulls are simplified to within this (see _hull_vertices)
COLLISION_MODES = ("decomposition", "hull")    # settle(collision=...): see its "Shapes"
GRAVITY_M_S2 = 9.81


class PhysicsError(DltposeError):
    """Physics could not place the scene (e.g. every target left the bin)."""


@dataclass
class RemovedObject:
    """A dynamic object physics took out of the scene. ``reason``: ``"outside_xy"`` (it left the
    region's x/y extent: over a bin wall, off the floor), ``"below_floor"`` (it fell through the
    floor), ``"above_max_z"`` or ``"not_at_rest"`` (still falling or tumbling at the time limit);
    ``detail`` says by how much; ``position_mm``: its origin's final world position (mm)."""
    name: str
    role: str
    obj_id: int
    reason: str
    detail: str
    position_mm: tuple[float, float, float]


@dataclass
class PhysicsReport:
    """What :func:`settle` did.

    ``sim_time_s``: simulated seconds; ``frames``: frames stepped, each ``substeps`` Bullet steps
    of ``1 / (frame_rate * substeps)`` s; ``wall_s``: wall-clock seconds of the whole call,
    ``cpu_s`` its process CPU seconds (steadier on a shared machine); ``settled``: every body
    still in the region moved less than ``settle_threshold_mm`` over the last
    ``settle_window_s`` (else the run stopped at the time limit); ``max_motion_mm``: the largest
    such motion of a kept body at the end, ``moving``: the kept bodies above the rest threshold
    (slow creep, in contact with others: their poses are valid ones of a heap still slumping);
    ``kept``: names of the dynamic objects left in the scene; ``removed``: those taken out, with
    the reason; ``params``: the settings used."""
    scene_id: int
    sim_time_s: float
    frames: int
    settled: bool
    max_motion_mm: float
    n_dynamic: int
    n_targets_kept: int
    wall_s: float = 0.0
    cpu_s: float = 0.0
    kept: list[str] = field(default_factory=list)
    removed: list[RemovedObject] = field(default_factory=list)
    moving: list[str] = field(default_factory=list)
    params: dict = field(default_factory=dict)

    @property
    def removed_names(self) -> list[str]:
        return [r.name for r in self.removed]

    def summary(self) -> dict:
        """A JSON-ready dict (what :func:`settle` stores in ``scene.physics``)."""
        d = asdict(self)
        d["removed"] = [dict(asdict(r), position_mm=list(r.position_mm)) for r in self.removed]
        d["n_removed"] = len(self.removed)
        return d


# ---------------------------------------------------------------------------------------------
# Geometry (numpy, mm, model frame unless said otherwise)

@dataclass(frozen=True)
class _Shape:
    """A dynamic body's geometry. ``hull_mm``: the vertices of the mesh's exact convex hull
    (what the bounds check transforms); ``collision_mm``: the hull simplified and shrunk by the
    collision margin (:func:`_collision_points`): the points handed to Blender for a single-hull
    body, and for every body the points that measure motion. ``parts``: for a body that collides
    as convex parts, one ``(points_mm, margin_mm)`` per part (:func:`_part_collision`), else
    empty."""
    hull_mm: np.ndarray
    collision_mm: np.ndarray
    parts: tuple[tuple[np.ndarray, float], ...] = ()


def _hull_vertices(vertices_mm: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """A subset of the convex hull's vertices whose hull is within ``tolerance_mm`` of the full
    one (every vertex at most that far outside it), in input order (deterministic); with
    ``tolerance_mm`` <= 0, all the hull's vertices.

    Why: Bullet's convex-hull collision cost grows with the vertex count (its support function
    scans them all; 20 IC-BIN bodies simulate ~2x faster as 8-vertex boxes than as full hulls),
    and a scanned or finely tessellated model has hundreds (IC-BIN's cup: 768, mostly on the
    rim's bead). The reduced hull lies inside the true one, so bodies may sink into each other by
    at most the tolerance. Quickhull-style greedy: start from 4 far-apart vertices, then in each
    round every facet of the current hull takes its farthest outlier, until none is beyond the
    tolerance."""
    from scipy.spatial import ConvexHull
    v = np.asarray(vertices_mm, dtype=np.float64)
    try:
        h = v[np.sort(ConvexHull(v).vertices)]
    except Exception:       # flat or degenerate point set: keep all points
        return np.ascontiguousarray(v)
    if tolerance_mm <= 0 or len(h) <= 8:
        return np.ascontiguousarray(h)
    c = h.mean(0)
    idx = [int(np.argmax(np.linalg.norm(h - c, axis=1)))]
    d = np.linalg.norm(h - h[idx[0]], axis=1)
    for _ in range(3):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(h - h[i], axis=1))
    chosen = np.zeros(len(h), dtype=bool)
    chosen[idx] = True
    while not chosen.all():
        try:
            eq = ConvexHull(h[chosen]).equations        # n . x + offset <= 0 inside
        except Exception:   # the seeds are coplanar: add the farthest remaining point
            chosen[int(np.argmax(np.where(chosen, -np.inf, d)))] = True
            continue
        dist = h @ eq[:, :3].T + eq[:, 3]              # (points, facets): > 0 outside
        if dist.max() <= tolerance_mm:
            break
        chosen[np.unique(np.argmax(dist, axis=0)[dist.max(0) > tolerance_mm])] = True
    return np.ascontiguousarray(h[chosen])


def _shrunk_hull(hull_mm: np.ndarray, margin_mm: float) -> np.ndarray:
    """The vertices of the convex hull of ``hull_mm`` with every face moved inward by
    ``margin_mm``.

    Why: Bullet's collision surface is the shape grown by its margin. Blender embeds (pre-shrinks)
    a convex hull only for its own default margin (``use_margin`` off: 40 mm); with a custom
    margin it hands Bullet the raw hull, and every body would rest ``margin_mm`` above whatever
    it lies on. Shrunk hull + margin = the model's hull with edges rounded by the margin, as
    Bullet's own embedding gives. A body thinner than twice the margin keeps its raw hull (and
    rests up to the margin too high)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection
    if margin_mm <= 0:
        return hull_mm
    try:
        eq = ConvexHull(hull_mm).equations.copy()     # n . x + d <= 0 inside, |n| = 1
        eq[:, 3] += margin_mm                          # each plane moved inward by the margin
        # A point strictly inside the shrunk hull: the vertex mean if it is, else the Chebyshev
        # centre (centre of the largest inscribed ball, a small linear programme).
        inner = hull_mm.mean(0)
        if -(eq[:, :3] @ inner + eq[:, 3]).max() < 1e-3:
            res = linprog(c=[0, 0, 0, -1], A_ub=np.hstack([eq[:, :3], np.ones((len(eq), 1))]), b_ub=-eq[:, 3],
                          bounds=[(None, None)] * 3 + [(0, None)], method="highs")
            if not res.success or res.x[3] < 1e-3:
                return hull_mm
            inner = res.x[:3]
        pts = HalfspaceIntersection(eq, inner).intersections
        return np.ascontiguousarray(pts[np.sort(ConvexHull(pts).vertices)])
    except Exception:       # degenerate (flat) hull: nothing to shrink
        return hull_mm


def _collision_points(hull_mm: np.ndarray, margin_mm: float, tolerance_mm: float) -> np.ndarray:
    """Simplify (half the tolerance), shrink by the margin, simplify again (the other half): the
    points whose hull, grown by Bullet's margin, is the model's hull to within ``tolerance_mm``
    (never larger: both simplifications only cut corners)."""
    coarse = _hull_vertices(hull_mm, tolerance_mm / 2)
    return _hull_vertices(_shrunk_hull(coarse, margin_mm), tolerance_mm / 2)


def _inscribed_radius(hull_mm: np.ndarray) -> float:
    """The radius (mm) of the largest ball inside the convex hull of ``hull_mm`` (its Chebyshev
    centre, a small linear programme); 0 for a flat or degenerate point set."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull
    try:
        eq = ConvexHull(hull_mm).equations
    except Exception:
        return 0.0
    res = linprog(c=[0, 0, 0, -1], A_ub=np.hstack([eq[:, :3], np.ones((len(eq), 1))]), b_ub=-eq[:, 3],
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    return float(res.x[3]) if res.success else 0.0


PART_MARGIN_FRACTION = 0.5    # a part's margin is at most this fraction of its inscribed radius


def _part_collision(part_mm: np.ndarray, margin_mm: float, tolerance_mm: float) -> tuple[np.ndarray, float]:
    """One convex part's collision points and margin: as :func:`_collision_points`, with the
    margin capped at ``PART_MARGIN_FRACTION`` of the part's inscribed radius.

    Why: a decomposed thin-walled model (IC-BIN's cup: a 0.9 mm paper wall) can have parts
    thinner than twice the margin, which cannot be shrunk by it (:func:`_shrunk_hull` keeps
    their raw hull) and would grow by the whole margin on every side. With the capped margin
    every part's collision surface stays within its hull, as a single hull's does. (The cup's 24
    parts have inscribed radii of 0.5-3.6 mm: 7 get margins of 0.27-0.98 mm.)"""
    coarse = _hull_vertices(part_mm, tolerance_mm / 2)
    m = min(float(margin_mm), PART_MARGIN_FRACTION * _inscribed_radius(coarse))
    pts = _hull_vertices(_shrunk_hull(coarse, m), tolerance_mm / 2)
    pts.setflags(write=False)
    return pts, m


def _make_shape(vertices_mm: np.ndarray, margin_mm: float, tolerance_mm: float,
                parts_mm: tuple[np.ndarray, ...] = ()) -> _Shape:
    hull = _hull_vertices(vertices_mm, 0.0)
    coll = _collision_points(hull, margin_mm, tolerance_mm)
    hull.setflags(write=False)          # shared through the caches
    coll.setflags(write=False)
    # One part is the model's own hull: collide it as the single hull it is.
    parts = tuple(_part_collision(p, margin_mm, tolerance_mm) for p in parts_mm) if len(parts_mm) > 1 else ()
    return _Shape(hull, coll, parts)


@lru_cache(maxsize=256)
def _file_shape(path: str, mtime_ns: int, size: int, margin_mm: float, tolerance_mm: float,
                collision: str) -> _Shape:
    """The :class:`_Shape` of a BOP model file, cached across calls by path, modification stamp
    and parameters: reading and hulling a scanned model for every scene would cost as much as
    simulating a small one; memory stays bounded (at most 256 shapes of a few kB each, a few
    tens of kB with parts)."""
    from dltpose.bop import load_model
    parts = convex_parts.file_parts(path) if collision == "decomposition" else ()
    return _make_shape(load_model(path).vertices, margin_mm, tolerance_mm, parts)


_MESH_SHAPES: OrderedDict = OrderedDict()      # in-memory meshes: content digest -> _Shape (LRU)
_MESH_SHAPES_MAX = 64


def _object_shape(obj: SceneObject, margin_mm: float, tolerance_mm: float, collision: str = "hull") -> _Shape:
    if obj.mesh is not None:
        v = np.ascontiguousarray(obj.mesh.vertices, dtype=np.float64)
        f = obj.mesh.faces
        h = hashlib.sha1(v.tobytes())
        if collision == "decomposition" and f is not None:
            h.update(np.ascontiguousarray(f, dtype=np.int64).tobytes())
        key = (h.hexdigest(), v.shape, margin_mm, tolerance_mm, collision)
        if key in _MESH_SHAPES:
            _MESH_SHAPES.move_to_end(key)
        else:
            parts = convex_parts.mesh_parts(v, f, name=obj.name) if collision == "decomposition" else ()
            _MESH_SHAPES[key] = _make_shape(v, margin_mm, tolerance_mm, parts)
            while len(_MESH_SHAPES) > _MESH_SHAPES_MAX:
                _MESH_SHAPES.popitem(last=False)
        return _MESH_SHAPES[key]
    if obj.mesh_path is None:
        raise PhysicsError(f"object {obj.name!r} has neither a mesh nor a mesh_path")
    p = Path(obj.mesh_path).resolve()
    st = p.stat()
    return _file_shape(str(p), st.st_mtime_ns, st.st_size, float(margin_mm), float(tolerance_mm), collision)


def _is_centred_box(vertices_mm: np.ndarray, tol_mm: float = 1e-6) -> bool:
    """An axis-aligned box centred at the origin: what Blender's BOX shape assumes (it takes the
    object's dimensions and centres the box on the origin)."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    if np.any(np.abs(lo + hi) > tol_mm) or np.any(hi - lo <= 0):
        return False
    return bool(np.all(np.abs(np.abs(v) - hi) <= tol_mm))


def _thickened_box(vertices_mm: np.ndarray, pose_mm: np.ndarray, min_thickness_mm: float,
                   inside_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A static box (centred at its origin) grown along its thinnest axis to at least
    ``min_thickness_mm``, away from the point ``inside_mm`` (world), so that its face towards the
    region stays where it is: the grown box's corners (8, 3) and its pose (world, mm).

    Why: Blender gives Bullet no continuous collision detection, and a body falling at ~4 m/s
    moves 15 mm per 240 Hz step, more than the 10 mm bin floor: small bodies tunnel through it,
    not through the thickened one. Only the physics copy grows, outward (the floor downward,
    walls outward), so nothing a body inside the region can touch changes."""
    half = np.abs(np.asarray(vertices_mm, dtype=np.float64)).max(0)
    a = int(np.argmin(half))
    grow = max(0.0, min_thickness_mm - 2 * half[a])
    if grow == 0.0:
        return np.asarray(vertices_mm, dtype=np.float64), np.asarray(pose_mm, dtype=np.float64)
    axis = pose_mm[:3, a]
    away = np.sign(axis @ (pose_mm[:3, 3] - inside_mm)) or 1.0
    new_half = half.copy()
    new_half[a] += grow / 2
    T = np.array(pose_mm, dtype=np.float64)
    T[:3, 3] = T[:3, 3] + axis * away * grow / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * new_half
    return corners, T


def _orthonormalised(T: np.ndarray) -> np.ndarray:
    """Blender keeps matrices in float32; snap the rotation to the nearest proper rotation in
    float64 (SVD, deterministic), so the poses written as ground truth are exact rotations."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def _region_violation(hull_world_mm: np.ndarray, bounds_mm: tuple[float, float, float],
                      tol_mm: float) -> tuple[str, str] | None:
    """``(reason, detail)`` if a body (its hull vertices in world mm) is not inside the region
    |x| <= half_x, |y| <= half_y, 0 <= z <= max_z, each grown by ``tol_mm``; None if inside."""
    hx, hy, max_z = bounds_mm
    over = max(np.abs(hull_world_mm[:, 0]).max() - hx, np.abs(hull_world_mm[:, 1]).max() - hy)
    if over > tol_mm:
        return "outside_xy", f"{over:.1f} mm beyond the region's x/y extent (+-{hx:g} x +-{hy:g} mm)"
    zmin, zmax = hull_world_mm[:, 2].min(), hull_world_mm[:, 2].max()
    if zmin < -tol_mm:
        return "below_floor", f"lowest point at z = {zmin:.1f} mm, below the floor (z = 0)"
    if zmax > max_z + tol_mm:
        return "above_max_z", f"highest point at z = {zmax:.1f} mm, above the region's top ({max_z:g} mm)"
    return None


def _max_motion_mm(history: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Per body, how far its farthest-moving point moved between any pose in ``history``
    (W, N, 4, 4) mm and the last one. ``points_mm`` (N, P, 3): each body's hull vertices
    (padded by repetition); the displacement x -> (R_a - R_b) x + (t_a - t_b) is affine, so its
    largest norm over a convex body is reached at a hull vertex."""
    last = history[-1]
    dR = history[:, :, :3, :3] - last[:, :3, :3]                  # (W, N, 3, 3)
    dt = history[:, :, :3, 3] - last[:, :3, 3]                    # (W, N, 3)
    disp = points_mm[None] @ dR.transpose(0, 1, 3, 2) + dt[:, :, None, :]      # (W, N, P, 3)
    return np.sqrt(np.einsum("wnpi,wnpi->wnp", disp, disp).max(axis=(0, 2)))


def settle(scene: Scene, *, max_time_s: float = 2.0, extend_time_s: float = 2.0, frame_rate: float = 30.0,
           substeps: int = 8, solver_iterations: int = 10, settle_threshold_mm: float = 2.0,
           settle_window_s: float = 0.25, moving_threshold_mm: float = 10.0, margin_mm: float = 1.0,
           hull_tolerance_mm: float = HULL_TOLERANCE_MM, friction: float = 0.7, restitution: float = 0.3,
           linear_damping: float = 0.2, angular_damping: float = 0.9, bounds_tolerance_mm: float = 2.0,
           escape_mm: float = 50.0, static_min_thickness_mm: float = 100.0,
           collision: str = "decomposition", trace: list | None = None) -> PhysicsReport:
    """Drop every dynamic object of ``scene`` (targets and distractors) in Blender's rigid-body
    world, replace its ``pose`` by the settled one (4x4 model -> world, mm), and remove from
    ``scene.objects`` those that ended outside ``scene.bounds_mm`` or not at rest. Statics are
    passive (fixed) bodies and keep their poses. Masses are ``SceneObject.mass_kg``.

    Units: every length argument is in **mm** (converted to metres for Blender inside), times
    are simulated seconds. Defaults suit household objects of a few cm to ~15 cm dropped from up
    to ~0.8 m, as :func:`datagen.scene.sample.sample_scene` lays them out:

    * Time: ``frame_rate`` frames per simulated second, each ``substeps`` Bullet steps: 240 Hz.
      A body falling from 0.7 m reaches 3.7 m/s, 15 mm per step: fewer steps per second let
      small boxes (12-25 mm) dropped from 0.6-1 m tunnel through the floor. ``solver_iterations``
      per step (Blender's default).
    * Stopping: after each frame, the motion of every body still in the region (the largest
      displacement of any of its points over the last ``settle_window_s``) is measured. The run
      stops as soon as all are below ``settle_threshold_mm`` (at rest: 8 mm/s by default,
      BlenderProc's BOP recipe uses 1 cm/s), or, after ``max_time_s``, as soon as all are below
      ``moving_threshold_mm`` (only slow creep left, 40 mm/s), and at ``max_time_s +
      extend_time_s`` at the latest; bodies still above ``moving_threshold_mm`` then (falling,
      tumbling) are removed as ``"not_at_rest"``. Bullet has no rolling resistance, so cups on
      their side and heaps leaning on them creep at a few mm/s for seconds: IC-BIN bin scenes
      rarely meet the rest threshold and stop on the creep rule, with the creeping bodies (in
      contact, not in flight) listed in ``report.moving``; very few bodies are removed as not at
      rest.
    * Shapes: with ``collision="decomposition"`` (default) a concave model collides as its
      convex parts (:func:`datagen.convex_parts.file_parts`: CoACD, computed once per model and
      cached on disk; IC-BIN's cup: 24 parts, so a cup can lie in another's hollow), as one
      Blender ``COMPOUND`` body whose children are the parts; a nearly convex model (mesh volume
      over hull volume above 0.9: IC-BIN's carton, the primitive distractors) keeps a single hull,
      the same body as with ``collision="hull"``, where every body is one hull (the cup then
      rests on another's rim). Each hull or part is the convex hull of its vertices, simplified
      to within ``hull_tolerance_mm`` (speed) and shrunk by ``margin_mm``, Bullet's collision
      margin, which grows it back (Blender's default margin of 40 mm would make blobs of objects
      a few cm across); a part with an inscribed radius under twice the margin gets half that
      radius as its margin (:func:`_part_collision`). The bounds check always uses the model's exact full hull.
      Statics that are boxes centred at their origin (the bin, floor and walls) use
      Bullet's box shape (margin embedded), grown on their outer side to at least
      ``static_min_thickness_mm`` against tunnelling (:func:`_thickened_box`); other statics a
      triangle-mesh shape (grown by the margin).
    * Materials: ``friction`` and ``restitution`` per body; Bullet multiplies the two bodies'
      values, so contacts get friction 0.49 (paper and cardboard on plastic or cardboard) and
      restitution 0.09 (household objects barely bounce). ``linear_damping`` and
      ``angular_damping``: the fraction of velocity lost per second; the strong angular damping
      stands in for the rolling resistance Bullet lacks (with it, a cup dropped alone rests
      within 2.5 s), the linear one for drag (a 0.7 m drop lands 4 % slower).
    * Removal: a body is removed if a hull vertex lies more than ``bounds_tolerance_mm`` outside
      |x| <= half_x, |y| <= half_y, 0 <= z <= max_z (``scene.bounds_mm``). A body whose origin
      is ``escape_mm`` below the floor has fallen out and no longer holds up the rest test.
    * ``trace``: if a list, each frame's dynamic poses (N, 4, 4) mm are appended (diagnostics).

    Returns a :class:`PhysicsReport` and stores ``report.summary()`` in ``scene.physics``.
    Raises :class:`PhysicsError` (scene left untouched) if the scene had targets and none of
    them was placed.
    """
    import bpy

    t0, c0 = time.perf_counter(), time.process_time()
    if substeps < 1 or frame_rate <= 0 or max_time_s <= 0 or extend_time_s < 0:
        raise ValueError(f"settle: need substeps >= 1, frame_rate > 0, max_time_s > 0, extend_time_s >= 0 "
                         f"(got {substeps}, {frame_rate}, {max_time_s}, {extend_time_s})")
    if collision not in COLLISION_MODES:
        raise ValueError(f"settle: collision must be one of {', '.join(map(repr, COLLISION_MODES))} "
                         f"(got {collision!r})")
    params = dict(max_time_s=max_time_s, extend_time_s=extend_time_s, frame_rate=frame_rate, substeps=substeps,
                  solver_iterations=solver_iterations, settle_threshold_mm=settle_threshold_mm,
                  settle_window_s=settle_window_s, moving_threshold_mm=moving_threshold_mm, margin_mm=margin_mm,
                  hull_tolerance_mm=hull_tolerance_mm, friction=friction, restitution=restitution,
                  linear_damping=linear_damping, angular_damping=angular_damping,
                  bounds_tolerance_mm=bounds_tolerance_mm, static_min_thickness_mm=static_min_thickness_mm,
                  collision=collision)
    if collision == "decomposition":
        params["decomposition"] = dict(asdict(convex_parts.DEFAULT_PARAMS),
                                       convex_volume_ratio=convex_parts.CONVEX_VOLUME_RATIO,
                                       part_margin_fraction=PART_MARGIN_FRACTION)
    dynamic = [o for o in scene.objects if o.dynamic]
    statics = [o for o in scene.objects if not o.dynamic]
    for o in dynamic:
        if not o.mass_kg > 0:
            raise PhysicsError(f"scene {scene.scene_id}: object {o.name!r} has mass {o.mass_kg} kg; "
                               f"dynamic bodies need a positive mass")
    shapes = [_object_shape(o, margin_mm, hull_tolerance_mm, collision) for o in dynamic]
    n = len(dynamic)
    # Motion test points: the collision points (a few dozen per body), padded to one count
    # by repeating the last.
    n_pts = max((len(sh.collision_mm) for sh in shapes), default=1)
    test_points = np.zeros((n, n_pts, 3))
    for k, sh in enumerate(shapes):
        test_points[k] = sh.collision_mm[np.minimum(np.arange(n_pts), len(sh.collision_mm) - 1)]
    soft_frames = max(1, int(np.ceil(max_time_s * frame_rate - 1e-9)))
    max_frames = soft_frames + int(np.ceil(extend_time_s * frame_rate - 1e-9))
    window = max(2, int(round(settle_window_s * frame_rate)) + 1)

    created_objects, created_meshes = [], []
    bscene = bpy.data.scenes.new("dltpose_physics")
    rb_collection = None
    try:
        # A scene of our own, never the active one; 1 frame = 1 / frame_rate simulated seconds.
        bscene.render.fps = max(1, int(round(frame_rate)))
        bscene.render.fps_base = bscene.render.fps / float(frame_rate)
        bscene.use_gravity = True
        bscene.gravity = (0.0, 0.0, -GRAVITY_M_S2)     # m/s^2: Blender's world is in metres
        with bpy.context.temp_override(scene=bscene):
            bpy.ops.rigidbody.world_add()
        rbw = bscene.rigidbody_world
        rbw.substeps_per_frame = int(substeps)
        rbw.solver_iterations = int(solver_iterations)
        rbw.time_scale = 1.0
        rbw.point_cache.frame_start = 1
        rbw.point_cache.frame_end = max_frames + 1
        bscene.frame_start, bscene.frame_end = 1, max_frames + 1
        # Objects linked into the world's collection become rigid bodies: no operator (and its
        # view-layer update, ~1 ms) per body.
        rb_collection = bpy.data.collections.new("dltpose_physics_bodies")
        rbw.collection = rb_collection
        meshes: dict = {}                               # one Blender mesh per shape within a call

        def add_body(o: SceneObject, key, vertices_mm, faces, body_type: str, shape: str, pose_mm: np.ndarray | None,
                     parent=None, part_margin_mm: float | None = None, suffix: str = ""):
            if key not in meshes:
                meshes[key] = new_mesh(bpy, f"dltpose_physics_{len(meshes)}", vertices_mm, faces)
                created_meshes.append(meshes[key])
            bo = bpy.data.objects.new(f"dltpose_physics_{o.name}{suffix}", meshes[key])
            created_objects.append(bo)
            if parent is None:
                bo.matrix_world = to_blender(pose_mm)   # origin = model origin, scale 1, metres
            else:
                # A compound's part: Blender places it in the compound by its transform relative
                # to the parent, here the identity (new objects have identity basis and parent
                # inverse), so its model-frame points sit where they belong.
                bo.parent = parent
            bscene.collection.objects.link(bo)
            rb_collection.objects.link(bo)
            rb = bo.rigid_body
            if rb is None:                               # in case linking stops creating it
                with bpy.context.temp_override(scene=bscene, object=bo, active_object=bo, selected_objects=[bo],
                                               selected_editable_objects=[bo]):
                    bpy.ops.rigidbody.object_add(type=body_type)
                rb = bo.rigid_body
            rb.type = body_type
            rb.collision_shape = shape
            rb.use_margin = True                         # our margin, not Blender's 40 mm
            rb.collision_margin = (margin_mm if part_margin_mm is None else part_margin_mm) * M_PER_MM
            rb.friction = friction
            rb.restitution = restitution
            rb.use_deactivation = False                  # never freeze a body mid-slide
            if body_type == "ACTIVE":
                rb.mass = float(o.mass_kg)
                rb.linear_damping = linear_damping
                rb.angular_damping = angular_damping
                rb.mesh_source = "BASE"
            return bo

        def add_dynamic(o: SceneObject, sh: _Shape):
            if not sh.parts:
                return add_body(o, ("dynamic", id(sh)), sh.collision_mm, None, "ACTIVE", "CONVEX_HULL", o.pose)
            # A compound: Blender builds its shape from the children in the world's collection
            # whose parent it is (each needs a rigid body of its own for its shape and margin; it
            # gets no Bullet body), linked right after it, so the bodies keep scene order.
            body = add_body(o, ("compound", id(sh)), np.zeros((0, 3)), None, "ACTIVE", "COMPOUND", o.pose)
            for k, (pts, m) in enumerate(sh.parts):
                add_body(o, ("part", id(sh), k), pts, None, "ACTIVE", "CONVEX_HULL", None, parent=body,
                         part_margin_mm=m, suffix=f"_part{k:02d}")
            return body

        # Dynamic bodies first, in scene order (Bullet's results depend on insertion order).
        bodies = [add_dynamic(o, sh) for o, sh in zip(dynamic, shapes)]
        inside_mm = np.array([0.0, 0.0, scene.bounds_mm[2] / 2])
        for o in statics:
            if o.mesh is not None:
                verts, faces = o.mesh.vertices, o.mesh.faces
            else:
                from dltpose.bop import load_model
                m = load_model(o.mesh_path)
                verts, faces = m.vertices, m.faces
            if _is_centred_box(verts):
                corners, pose_mm = _thickened_box(verts, o.pose, static_min_thickness_mm, inside_mm)
                add_body(o, ("static", id(o)), corners, None, "PASSIVE", "BOX", pose_mm)
            else:
                add_body(o, ("static", id(o)), verts, faces, "PASSIVE", "MESH", o.pose)

        # Step frame by frame: the rigid-body cache simulates only consecutive frames.
        history: deque = deque(maxlen=window)
        settled, frames, motion = n == 0, 0, np.zeros(n)
        poses = np.array([o.pose for o in dynamic], dtype=np.float64).reshape(n, 4, 4)
        depsgraph = bscene.view_layers[0].depsgraph    # this scene's, not the active one
        bscene.frame_set(1)
        while not settled and frames < max_frames:
            frames += 1
            bscene.frame_set(1 + frames)
            poses = np.array([from_blender(b.evaluated_get(depsgraph).matrix_world)
                              for b in bodies]).reshape(n, 4, 4)
            history.append(poses)
            if trace is not None:
                trace.append(poses)
            if len(history) == window:
                motion = _max_motion_mm(np.stack(history), test_points)
                motion[poses[:, 2, 3] < -escape_mm] = 0.0    # fallen out: removed below anyway
                settled = bool(motion.max(initial=0.0) < settle_threshold_mm)
                if frames >= soft_frames and motion.max(initial=0.0) < moving_threshold_mm:
                    break            # only slow creep left
        sim_time = frames / float(frame_rate)
    finally:
        # Delete every datablock this call made (objects, meshes, the collection, and the scene
        # with its rigid-body world and point cache): calls stay independent and memory bounded.
        for bo in created_objects:
            bpy.data.objects.remove(bo, do_unlink=True)
        for me in created_meshes:
            bpy.data.meshes.remove(me, do_unlink=True)
        if rb_collection is not None:
            bpy.data.collections.remove(rb_collection)
        bpy.data.scenes.remove(bscene, do_unlink=True)

    # Sort the bodies into kept and removed, by their exact hull vertices in the world (mm).
    kept, removed, new_poses = [], [], {}
    for o, sh, T, m in zip(dynamic, shapes, poses, motion):
        T = _orthonormalised(T)
        bad = _region_violation(sh.hull_mm @ T[:3, :3].T + T[:3, 3], scene.bounds_mm, bounds_tolerance_mm)
        if bad is None and m >= moving_threshold_mm:
            bad = ("not_at_rest", f"moved {m:.1f} mm in the last {settle_window_s:g} s at the time limit")
        if bad is None:
            kept.append(o)
            new_poses[id(o)] = T
        else:
            removed.append(RemovedObject(o.name, o.role, o.obj_id, bad[0], bad[1], tuple(float(x) for x in T[:3, 3])))
    n_targets = sum(o.role == "target" for o in dynamic)
    n_targets_kept = sum(o.role == "target" for o in kept)
    if n_targets and not n_targets_kept:
        why = "; ".join(f"{r.name}: {r.reason}" for r in removed if r.role == "target")
        raise PhysicsError(f"scene {scene.scene_id}: physics placed no object: all {n_targets} targets left the "
                           f"region (x +-{scene.bounds_mm[0]:g} mm, y +-{scene.bounds_mm[1]:g} mm, "
                           f"z 0..{scene.bounds_mm[2]:g} mm), fell through the floor or never came to rest ({why})")
    kept_motion = {id(o): float(m) for o, m in zip(dynamic, motion) if id(o) in new_poses}
    scene.objects = [o for o in scene.objects if not o.dynamic or id(o) in new_poses]
    for o in kept:
        o.pose = new_poses[id(o)]
    report = PhysicsReport(scene_id=scene.scene_id, sim_time_s=sim_time, frames=frames, settled=settled,
                           max_motion_mm=max(kept_motion.values(), default=0.0), n_dynamic=n,
                           n_targets_kept=n_targets_kept, kept=[o.name for o in kept], removed=removed,
                           moving=[o.name for o in kept if kept_motion[id(o)] >= settle_threshold_mm],
                           params=params)
    report.wall_s = time.perf_counter() - t0
    report.cpu_s = time.process_time() - c0
    scene.physics = report.summary()
    return report
