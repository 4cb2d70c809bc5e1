"""The row stalk map drawn (:mod:`pipeline.stalks.rowmap`): a PNG for the command line, the
server and the console's review page.

matplotlib draws off-screen (a bare Figure saved through Agg: no display on a robot or a
server), and is imported only to draw: importing it is a noticeable part of a command's
start-up.
"""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np

from pipeline.cloud import atomic_write
from pipeline.stalks.rowmap import RowMap


def plot_png(m: RowMap, path: Path | str | None = None) -> bytes:
    """The map drawn as a PNG (returned, and written atomically to ``path`` if given): stalk
    positions along the row and across it, sized and coloured by diameter, gaps in red and
    uncovered stretches in grey; below, the counts per metre of each bin."""
    # A bare Figure, not pyplot: no backend is chosen or global state kept, so worker processes
    # and threads draw without a display; savefig renders PNG through Agg.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 5.5), dpi=100, layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    lo = m.covered[0][0] if m.covered else 0.0
    hi = m.covered[-1][1] if m.covered else 1.0
    for a, b in itertools.pairwise(m.covered):
        for ax in (top, bottom):
            ax.axvspan(a[1], b[0], color="0.85", lw=0)
    for g in m.gaps:
        top.axvspan(g.start_m, g.end_m, color="tab:red", alpha=0.15, lw=0)
    xs = [s.along_m for s in m.stalks]
    ys = [s.lateral_m for s in m.stalks]
    d = np.array([np.nan if s.diameter_mm is None else s.diameter_mm for s in m.stalks])
    # A stalk without a diameter is drawn at the mean one (or a typical 20 mm if none has one).
    fill = np.nan_to_num(d, nan=np.nanmean(d) if np.isfinite(d).any() else 20.0)
    sc = top.scatter(xs, ys, s=np.clip(fill, 3.0, 60.0) ** 2 / 8.0, c=fill, cmap="viridis",
                     edgecolors="k", linewidths=0.4)  # fmt: skip
    fig.colorbar(sc, ax=top, label="diameter (mm)")
    s = m.summary()
    mean = s["mean_diameter_mm"]
    diam = "" if mean is None else f", mean diameter {mean:.1f} mm"
    top.set_title(f"{s['stalks']} stalks over {s['length_m']:.2f} m: {s['stalks_per_metre']:.1f} "
                  f"per metre{diam}, {s['gaps']} gaps", fontsize=10)  # fmt: skip
    top.set_ylabel("across the row (m)")
    for b in m.bins:
        if b.per_metre is not None:
            bottom.bar(b.start_m, b.per_metre, width=b.end_m - b.start_m, align="edge",
                       color="tab:green", edgecolor="k", linewidth=0.5)  # fmt: skip
    bottom.axhline(m.per_metre, color="k", ls="--", lw=0.8, label=f"row: {m.per_metre:.1f}/m")
    bottom.legend(loc="upper right", fontsize=8)
    bottom.set_ylabel("stalks per metre")
    bottom.set_xlabel("along the row (m)")
    bottom.set_xlim(lo - 0.02 * (hi - lo), hi + 0.02 * (hi - lo))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    data = buf.getvalue()
    if path is not None:
        with atomic_write(path) as f:
            f.write(data)
    return data
