"""The figures of ``torchpref reproduce`` and ``torchpref plot``: one style per method."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from ..errors import ValidationError
from .config import TaskSpec
from .curves import Curve, band, by_label

# Okabe & Ito's colour-blind-safe palette (black first), then line styles once it runs out.
OKABE_ITO = ("#000000", "#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7")
LINESTYLES = ("-", "--", ":", "-.")
AXIS_LABELS = {
    "queries": "queries answered N",
    "seconds": "wall-clock seconds (sampling + selection)",
    "alignment": "alignment m = w_hat . w_true / |w_hat|",
    "holdout": "holdout accuracy (share of held-out pairs)",
}


# ---- plots ------------------------------------------------------------------------------------


# one colour per method, whatever else is plotted beside it (reproduce's figures and plot's)
METHOD_COLOURS = {
    "random": OKABE_ITO[0],
    "greedy": OKABE_ITO[1],
    "medoids": OKABE_ITO[2],
    "boundary_medoids": OKABE_ITO[3],
    "successive_elimination": OKABE_ITO[5],
    "dpp": OKABE_ITO[6],
    "nonbatch": OKABE_ITO[7],
}


def method_style(label: str, index: int = 0) -> tuple[str, str]:
    """``(colour, line style)`` of a line: the colour of the method its label starts with.

    The same method gets the same colour in every figure, whichever others share it; lines
    scored by information gain are dashed, so a method's two objectives stay apart. Labels
    of no known method take the palette in order (``index``).

    >>> method_style("greedy") == method_style("greedy (volume_removal)")
    True
    >>> method_style("dpp_ig")[1], method_style("dpp (information_gain)")[1], method_style("dpp")[1]
    ('--', '--', '-')
    """
    text = label.split(": ")[-1].strip()
    known = [m for m in METHOD_COLOURS if text.startswith(m)]
    colour = METHOD_COLOURS[max(known, key=len)] if known else OKABE_ITO[index % len(OKABE_ITO)]
    gain = "information_gain" in text or re.search(r"_ig\b", text) is not None
    return colour, "--" if gain else "-"


def plot_curves(
    curves: list[Curve],
    path: str | os.PathLike,
    *,
    x: str = "queries",
    y: str = "alignment",
    title: str | None = None,
    order: Sequence[str] | None = None,
) -> list[Path]:
    """One line per label with its standard-error band over seeds; writes PNG and SVG.

    Args:
        curves: the runs (any labels, any seeds).
        path: the PNG's path; the SVG gets the same stem.
        x: ``queries`` (queries answered) or ``seconds`` (cumulative sampling and selection time).
        y: ``alignment`` or ``holdout``.
        title: the plot's title (None: none).
        order: the labels' order in the legend (None: as first seen).

    Returns:
        The two files written.
    """
    try:
        import matplotlib
    except ImportError:
        from ..errors import MissingDependencyError

        raise MissingDependencyError(
            'plots need matplotlib; install it with: pip install "torchpref[viz]"'
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if x not in ("queries", "seconds"):
        raise ValidationError(f"unknown x axis '{x}'; known: queries, seconds")
    if y not in ("alignment", "holdout"):
        raise ValidationError(f"unknown y axis '{y}'; known: alignment, holdout")
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    groups = by_label(curves, order)
    fig, ax = plt.subplots(figsize=(8.4, 4.4))
    for i, (label, group) in enumerate(groups.items()):
        xs, means, ses = band(group, x, y)
        if x == "seconds":  # a log axis: times of 0 (nothing sampled yet) have no place on it
            keep = [j for j, v in enumerate(xs) if v > 0]
            xs, means, ses = [xs[j] for j in keep], [means[j] for j in keep], [ses[j] for j in keep]
        if not xs:
            continue
        colour, style = method_style(label, i)
        lo = [m - s for m, s in zip(means, ses)]
        hi = [m + s for m, s in zip(means, ses)]
        seeds = f"{len(group)} seed{'' if len(group) == 1 else 's'}"
        ax.plot(xs, means, color=colour, linestyle=style, label=f"{label} ({seeds})", lw=1.6)
        ax.fill_between(xs, lo, hi, color=colour, alpha=0.18, linewidth=0)
    if x == "seconds":
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # N is a count: no 2.5 or 7.5
    ax.set_xlabel(AXIS_LABELS[x])
    ax.set_ylabel(AXIS_LABELS[y])
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    # beside the axes, never over the data; the bands say what they are
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              title="mean, band: ±1 standard error over seeds", title_fontsize=7)  # fmt: skip
    fig.tight_layout()
    png = Path(path).with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    svg = png.with_suffix(".svg")
    fig.savefig(png, dpi=130, bbox_inches="tight")
    fig.savefig(svg, bbox_inches="tight")
    plt.close(fig)
    return [png, svg]


def plot_title(task: TaskSpec, x: str) -> str:
    """A figure's title from what ran: the task, the axis and the pool's size.

    >>> plot_title(TaskSpec(name="lds", pool_size=300), "seconds")
    'lds: alignment against seconds of sampling and selection (K = 300)'
    """
    against = "N" if x == "queries" else "seconds of sampling and selection"
    if task.pairs_from is not None:
        pool = f"all pairs of {task.pairs_from} trajectories"
        pool += f", K = {task.pool_size:,}".replace(",", " ") if task.pool_size is not None else ""
    elif task.pool_size is not None:
        pool = f"K = {task.pool_size:,}".replace(",", " ")
    else:
        pool = ""
    return f"{task.label or task.name}: alignment against {against}" + (f" ({pool})" if pool else "")
