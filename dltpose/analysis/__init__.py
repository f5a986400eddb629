"""Surface-accuracy analysis: ``python -m dltpose.analysis`` (:mod:`dltpose.analysis.command`).

- :mod:`dltpose.analysis.surface`: surface-error percentiles and the paper's Fig. 5 / Fig. S.1 on
  simulated noise, with PNG plots (the names below).
- :mod:`dltpose.analysis.structure`: the structure of a surface-point error (rigid-fit residual,
  spread ratio, half-turned fits, symmetry-aware pose error).
- :mod:`dltpose.analysis.diagnose`: the diagnosis of a trained run beside an untrained network,
  the per-crop mean radius and the oracle, and the pose stage's error budget.
"""
from dltpose.analysis.surface import (PERCENTILES, noise_sweep, percentile_table, plot_noise_sweep,
                                      plot_surface_error, surface_errors)

__all__ = ["PERCENTILES", "noise_sweep", "percentile_table", "plot_noise_sweep", "plot_surface_error", "surface_errors"]
