"""Matplotlib on the Agg backend, without pyplot's global state: figures to small PNG bytes."""
from __future__ import annotations

import io
import warnings

import matplotlib

matplotlib.use("Agg")
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

DPI = 80  # keeps a 10 x 6 in figure near 100 kB
MAX_BYTES = 150_000


def figure(width: float = 9.0, height: float = 5.0, rows: int = 1, cols: int = 1, constrained: bool = False, **kw):
    """A figure and its (rows, cols) axes; `constrained` layout for colorbars spanning axes."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def png(fig) -> bytes:
    """The figure as PNG; re-rendered at lower resolution if it would exceed MAX_BYTES."""
    if fig.get_layout_engine() is None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            fig.tight_layout()
    dpi = DPI
    while True:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
        data = buf.getvalue()
        if len(data) <= MAX_BYTES or dpi <= 40:
            return data
        dpi = int(dpi * 0.8)


def boxplot(ax, groups: list, positions, color: str, width: float = 0.25, label: str | None = None):
    """Five-number summaries (min, quartiles, max: whiskers at the extremes, as the seed's)."""
    bp = ax.boxplot(groups, positions=positions, widths=width, whis=(0, 100), patch_artist=True,
                    manage_ticks=False)
    for patch in bp["boxes"]:
        patch.set(facecolor=color, alpha=0.45, edgecolor=color)
    for part in ("whiskers", "caps", "medians"):
        for line in bp[part]:
            line.set(color=color)
    if label:
        ax.plot([], [], color=color, lw=6, alpha=0.45, label=label)
    return bp
