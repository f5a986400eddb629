"""BOP evaluation: pose errors as the official BOP toolkit computes them, and their scores.

:mod:`dltpose.eval.errors` holds the error functions (MSSD, MSPD, ADD, ADI, VSD) with the
toolkit's symmetry expansion and shortcuts; :mod:`dltpose.eval.depth_render` a numpy z-buffer
that renders the model depth images VSD needs. Units: mm and px; OpenCV camera frame; poses map
model -> camera, ``x_cam = R @ x + t``. Nothing heavy is imported here, so worker processes can
import the submodules they need.
"""
