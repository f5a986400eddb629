"""Deprecated: the old ``dltpose.pose_error`` front of :mod:`dltpose.eval.errors`, kept (importable
as ``dltpose.pose_error``) for one release; the project itself uses :mod:`dltpose.eval.errors`.

``symmetry_transforms`` returns the toolkit's symmetry list (S, 4, 4): with a continuous
symmetry, ceil(pi / max_sym_disc_step) rotations per continuous axis (the identity first),
combined with the identity and every discrete symmetry. ``mssd`` is the toolkit's; ``mspd`` keeps
this module's argument order (pts before K); :func:`dltpose.eval.errors.mspd` takes the
toolkit's (K before pts).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dltpose.eval import errors as _errors
from dltpose.eval.errors import add, adi, mssd, symmetry_transforms  # noqa: F401  (re-exported)
from dltpose.eval.errors import project_points as project  # noqa: F401  (re-exported)


def mspd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray, K: np.ndarray,
         syms: np.ndarray | Sequence[np.ndarray] | None = None) -> float:
    """Maximum symmetry-aware projection distance (px) over model points ``pts`` (N, 3) mm under
    K (3, 3); see :func:`dltpose.eval.errors.mspd` (same error, K before pts)."""
    return _errors.mspd(R_est, t_est, R_gt, t_gt, K, pts, syms)
