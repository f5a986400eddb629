"""The pose stage: dense surface points to a rigid pose, then its refinement against depth.

- :mod:`dltpose.pose.dlt`: radial distances to N_k >= 4 keypoints -> object-frame points (DLT).
- :mod:`dltpose.pose.ransac`: Umeyama and RANSAC-Umeyama between object and camera points.
- :mod:`dltpose.pose.icp`: point-to-plane ICP, several starts batched.
- :mod:`dltpose.pose.icp_starts`: the shape's half-turns, extra ICP starts.
- :mod:`dltpose.pose.nearest_grid`: the voxel nearest-sample lookup ICP queries.

Lengths in mm; poses map model -> OpenCV camera (``x_cam = R @ x_obj + t``). The names below are
the package's public API (``from dltpose.pose import icp, ransac_umeyama, umeyama``).
"""
from dltpose.geometry.rotations import rotation_angle_deg as rotation_error_deg  # noqa: F401  (its former name here)
from dltpose.geometry.rotations import rotation_from_axis_angle  # noqa: F401
from dltpose.pose.icp import IcpResult, icp  # noqa: F401
from dltpose.pose.ransac import RansacResult, ransac_umeyama, umeyama, umeyama_batch  # noqa: F401
