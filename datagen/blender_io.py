"""The boundary between the project and ``bpy``, shared by physics and the Cycles renderer.

* Units: the project works in **millimetres**, Blender in **metres** (Bullet's tolerances, Cycles'
  ray offsets and light falloff assume metre-sized worlds). Every length crosses here, through
  :data:`M_PER_MM` / :data:`MM_PER_M`: mesh vertices once, when the Blender mesh is made
  (:func:`new_mesh`), pose translations at every hand-over (:func:`to_blender`, :func:`from_blender`).
  Rotations are unitless; masses stay kg, times s, light powers W.
* Matrices: project poses are (4, 4) float64 numpy arrays (model -> world); Blender's are
  ``mathutils.Matrix`` (float32 inside Blender).
* Output: Blender prints per-frame lines on the process's stdout (file descriptor 1), which
  :func:`quiet_stdout` silences.

``bpy`` is passed in by the caller (importing it takes seconds, so callers import it lazily);
``mathutils`` (which comes with bpy) is imported on use.
"""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager

import numpy as np

M_PER_MM = 1e-3           # Blender length (m) = project length (mm) * M_PER_MM
MM_PER_M = 1e3


def as_matrix(T: np.ndarray):
    """A (4, 4) array as a Blender ``Matrix``, values unchanged (already in metres)."""
    from mathutils import Matrix
    return Matrix(np.asarray(T, dtype=np.float64).tolist())


def to_blender(pose_mm: np.ndarray):
    """A project pose (4x4, translation in mm) as a Blender matrix (translation in m)."""
    T = np.array(pose_mm, dtype=np.float64)
    T[:3, 3] *= M_PER_MM
    return as_matrix(T)


def from_blender(matrix_world) -> np.ndarray:
    """A Blender ``matrix_world`` (m; float32 inside Blender) as a project pose (4x4, mm, float64)."""
    T = np.array(matrix_world, dtype=np.float64)
    T[:3, 3] *= MM_PER_M
    return T


def new_mesh(bpy, name: str, vertices_mm: np.ndarray, faces: np.ndarray | None = None):
    """A new Blender mesh datablock ``name`` of ``vertices_mm`` (V, 3) (model frame, mm) scaled to
    metres, with triangles ``faces`` (F, 3) vertex indices, counter-clockwise seen from outside;
    faces may be omitted (convex-hull and box shapes need only the vertices)."""
    me = bpy.data.meshes.new(name)
    v = np.asarray(vertices_mm, dtype=np.float64) * M_PER_MM
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.astype(np.float32).ravel())
    if faces is not None and len(faces):
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        me.loops.add(f.size)
        me.loops.foreach_set("vertex_index", f.ravel())
        me.polygons.add(len(f))
        me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    me.update()
    return me


@contextmanager
def quiet_stdout(quiet: bool = True):
    """Send the process's stdout (file descriptor 1, where Blender prints "Saved: ..." per
    frame) to /dev/null meanwhile; errors still arrive as Python exceptions."""
    if not quiet:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
