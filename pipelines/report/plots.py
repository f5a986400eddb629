"""The report's own plots as deterministic PNG bytes (no Software or date metadata): training
curves and the recall sweep (the paper's Fig. 6)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dltpose.analysis.pictures import png_bytes as _png, pyplot as _pyplot


def plot_training(name: str, history: Sequence[dict]) -> bytes:
    """Train and validation loss against epoch (log scale when every loss is positive)."""
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    ep = [int(h["epoch"]) for h in history]
    tr = [float(h["train_loss"]) if h.get("train_loss") is not None else np.nan for h in history]
    va = [float(h["val_loss"]) if h.get("val_loss") is not None else np.nan for h in history]
    with plt.rc_context({"svg.hashsalt": "dltpose-report"}):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        ax.plot(ep, tr, "o-", ms=3, label="train")
        ax.plot(ep, va, "s-", ms=3, label="validation")
        vals = np.array([v for v in tr + va if np.isfinite(v)])
        if vals.size and (vals > 0).all():
            ax.set_yscale("log")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set(xlabel="epoch", ylabel="loss", title=f"{name}: training curves")
        ax.grid(alpha=0.3)
        ax.legend()
        return _png(fig)


def recall_curves(scores: dict) -> dict[str, tuple[list[float], list[float]]]:
    """{"MSSD": (thresholds as fraction of diameter, recall), "MSPD": (px, recall), "VSD":
    (thresholds, recall averaged over tau)} from a scores.json's ``recalls`` and ``thresholds``."""
    from dltpose.eval.scoring import MSPD_THS, MSSD_THS, VSD_THS

    r, th = scores["recalls"], scores.get("thresholds", {})
    vsd = np.asarray(r["vsd"], dtype=np.float64)           # [tau][th]
    return {"MSSD": ([float(x) for x in th.get("mssd_fraction_of_diameter", MSSD_THS)], [float(x) for x in r["mssd"]]),
            "MSPD": ([float(x) for x in th.get("mspd_px_at_width_640", MSPD_THS)], [float(x) for x in r["mspd"]]),
            "VSD": ([float(x) for x in th.get("vsd", VSD_THS)], [float(x) for x in vsd.mean(axis=0)])}


def plot_recall_sweep(curves: dict[str, dict[str, tuple[list[float], list[float]]]]) -> bytes:
    """The paper's Fig. 6: recall vs threshold for MSSD, MSPD and VSD, one curve per setting
    (``curves``: {setting label: :func:`recall_curves`})."""
    plt = _pyplot()
    xlabels = {"MSSD": "MSSD threshold (fraction of diameter)", "MSPD": "MSPD threshold (px at width 640)",
               "VSD": "VSD threshold (recall averaged over tau)"}
    with plt.rc_context({"svg.hashsalt": "dltpose-report"}):
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
        for ax, metric in zip(axes, ("MSSD", "MSPD", "VSD")):
            for (label, c), marker in zip(curves.items(), ("o-", "s--", "^:")):
                x, y = c[metric]
                ax.plot(x, y, marker, ms=4, label=label)
            ax.set(xlabel=xlabels[metric], ylabel="recall", title=f"{metric} recall", ylim=(-0.02, 1.02))
            ax.grid(alpha=0.3)
            ax.legend()
        return _png(fig)
