"""DLTPose: 6DoF object pose from dense radial-distance estimates (Jadhav & Greenspan).

Packages, core first (each depends only on those before it; docs/architecture.md draws it):
:mod:`dltpose.bop` (the BOP data format), :mod:`dltpose.datasets` (presets, models, models_info),
:mod:`dltpose.geometry` (rotations, shapes, symmetries, keypoints, dense ground-truth maps),
:mod:`dltpose.pose` (DLT, RANSAC-Umeyama, ICP), :mod:`dltpose.learn` (crops, samples, network,
losses), :mod:`dltpose.train`, :mod:`dltpose.detector`, :mod:`dltpose.infer`, :mod:`dltpose.eval`.

Units and frames everywhere: millimetres for models and translations, pixels for intrinsics,
OpenCV camera frame (x right, y down, z forward), poses (R, t) map model -> camera:
``x_cam = R @ x_model + t``.
"""
from dltpose import moved as _moved

__version__ = "0.1.0"

# Modules that moved into the packages above; the old names import for one release.
_moved.register({
    "dltpose.presets": "dltpose.datasets.presets",
    "dltpose.builtin_models": "dltpose.datasets.builtin_models",
    "dltpose.models_info": "dltpose.datasets.models_info",
    "dltpose.dataset_info": "dltpose.datasets.info",
    "dltpose.shape": "dltpose.geometry.shape",
    "dltpose.symmetry": "dltpose.geometry.symmetry",
    "dltpose.keypoints": "dltpose.geometry.keypoints",
    "dltpose.canonical_pose": "dltpose.geometry.canonical_pose",
    "dltpose.gt": "dltpose.geometry.dense_maps",
    "dltpose.dlt": "dltpose.pose.dlt",
    "dltpose.icp_starts": "dltpose.pose.icp_starts",
    "dltpose.nearest_grid": "dltpose.pose.nearest_grid",
    "dltpose.crop": "dltpose.learn.crop",
    "dltpose.augment": "dltpose.learn.augment",
    "dltpose.network": "dltpose.learn.network",
    "dltpose.losses": "dltpose.learn.losses",
    "dltpose.checkpoint": "dltpose.learn.checkpoint",
    "dltpose.dataset": "dltpose.learn.samples",
    "dltpose.pose_error": "dltpose.eval.deprecated",
})
