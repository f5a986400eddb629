"""Geometry of objects and their ground truth, plain numpy (mm, object frame unless stated):
:mod:`~dltpose.geometry.rotations`, :mod:`~dltpose.geometry.shape` (surface samples, oriented
box, diameter), :mod:`~dltpose.geometry.symmetry` (detection from the mesh),
:mod:`~dltpose.geometry.keypoints` (``python -m dltpose.keypoints``),
:mod:`~dltpose.geometry.canonical_pose` (one pose per view of a symmetric object: the target transform)
and :mod:`~dltpose.geometry.dense_maps` (per-pixel radial and NOCS maps from depth and pose)."""
