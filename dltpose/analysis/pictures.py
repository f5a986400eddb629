"""Matplotlib for the project's plots: the headless backend, and a figure as PNG bytes that depend
only on what is drawn (no Software or date metadata)."""
from __future__ import annotations

import io


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def png_bytes(fig, dpi: int = 100) -> bytes:
    """The figure as PNG bytes without Software/date metadata (the same drawing gives the same
    bytes), then closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    pyplot().close(fig)
    return buf.getvalue()
