"""Inference: RGB-D images to BOP'19 pose estimates, ``python -m dltpose.infer``
(:mod:`dltpose.infer.command`).

- :mod:`dltpose.infer.models`: the run's networks and the object surfaces ICP aligns.
- :mod:`dltpose.infer.estimate`: the pose of each detected instance (network, DLT, RANSAC, ICP).
- :mod:`dltpose.infer.outputs`: pose overlays and per-instance surface points.
"""
from dltpose.infer.command import image_list, main  # noqa: F401
from dltpose.infer.estimate import STAGES, InstancePose, estimate_image, pose_from_radial  # noqa: F401
from dltpose.infer.models import (OracleRadial, PoseModel, RadialModel, SurfaceModel, load_pose_models,  # noqa: F401
                                  load_surfaces, oracle_radial_models)
from dltpose.infer.outputs import draw_overlay, save_points  # noqa: F401
