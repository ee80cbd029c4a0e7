"""The same-work experiment's statistics and report: tables, paired differences, one plot per setting."""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .same_work import SETTINGS, VARIANTS

REFERENCE: dict[str, dict[str, dict[int, tuple[float, float]]]] = {
    "S2": {
        "random (peer posterior)": {
            50: (0.841, 0.053),
            100: (0.890, 0.041),
            150: (0.961, 0.009),
            200: (0.970, 0.009),
        },
        "the paper's successive elimination": {
            50: (0.953, 0.017),
            100: (0.963, 0.010),
            150: (0.981, 0.005),
            200: (0.987, 0.003),
        },
        "APReL's DPP with information gain": {
            50: (0.947, 0.013),
            100: (0.983, 0.003),
            150: (0.990, 0.001),
            200: (0.989, 0.003),
        },
    },
    "S3": {
        "random (peer posterior)": {
            20: (0.551, 0.098),
            50: (0.692, 0.059),
            80: (0.795, 0.049),
            100: (0.849, 0.037),
        },
        "the paper's successive elimination": {
            20: (0.642, 0.065),
            50: (0.783, 0.035),
            80: (0.901, 0.012),
            100: (0.923, 0.006),
        },
        "APReL's DPP with information gain": {
            20: (0.637, 0.095),
            50: (0.895, 0.014),
            80: (0.932, 0.011),
            100: (0.963, 0.007),
        },
    },
}


# ---- statistics ------------------------------------------------------------------------------


def load_runs(out: str | os.PathLike) -> dict[str, dict[str, dict[int, dict]]]:
    """Every run under ``out``: ``{setting: {variant: {seed: result}}}``."""
    runs: dict[str, dict[str, dict[int, dict]]] = {}
    for path in sorted(Path(out).glob("*/*/seed_*.json")):
        r = json.loads(path.read_text())
        runs.setdefault(r["setting"], {}).setdefault(r["variant"], {})[int(r["seed"])] = r
    return runs


def mean_se(values: list[float]) -> tuple[float, float, int]:
    """Mean, standard error of the mean (NaN for one value) and count."""
    v = [x for x in values if x is not None and not math.isnan(x)]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(v) / n
    if n < 2:
        return mean, math.nan, n
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1))
    return mean, sd / math.sqrt(n), n


def wilcoxon_p(diffs: list[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences.

    1.0 when every difference is 0 (no evidence of a difference), NaN without differences.
    Zero differences are dropped (``zero_method="wilcox"``); ties among the rest fall back to
    the normal approximation where scipy needs it.
    """
    from scipy.stats import wilcoxon

    d = np.asarray([x for x in diffs if x is not None and not math.isnan(x)], dtype=float)
    if d.size == 0:
        return math.nan
    if np.all(d == 0):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def order_variants(names) -> list[str]:
    """Variant names in the VARIANTS order, unknown ones after them sorted."""
    known = [n for n in VARIANTS if n in names]
    return known + sorted(n for n in names if n not in VARIANTS)


def summary(runs: dict[str, dict[int, dict]], checkpoints: list[int]) -> dict[str, dict]:
    """Per variant: alignment (mean, SE, runs) at each N, and the run's other figures."""
    table = {}
    for variant in order_variants(runs):
        rows = list(runs[variant].values())
        entry = {n: mean_se([r["checkpoints"].get(str(n)) for r in rows]) for n in checkpoints}
        entry["ess"] = mean_se([r["ess"] for r in rows])
        rh = [r["r_hat"] for r in rows if r["r_hat"] is not None and not math.isnan(r["r_hat"])]
        entry["r_hat_max"] = max(rh) if rh else math.nan
        entry["repeats"] = mean_se([r["repeats"] for r in rows])
        entry["seconds"] = mean_se([r["seconds"] for r in rows])
        table[variant] = entry
    return table


def paired(runs: dict[str, dict[int, dict]], baseline: str, checkpoints: list[int]) -> dict[str, dict]:
    """Per variant: the paired differences against ``baseline`` at each N over their common seeds.

    Each entry: ``{"mean", "se", "n", "wins", "losses", "p"}`` (wins: seeds where the variant's
    alignment is higher).
    """
    if baseline not in runs:
        return {}
    base = runs[baseline]
    table = {}
    for variant in order_variants(runs):
        if variant == baseline:
            continue
        seeds = sorted(set(runs[variant]) & set(base))
        entry = {}
        for n in checkpoints:
            d = []
            for s in seeds:
                a, b = runs[variant][s]["checkpoints"].get(str(n)), base[s]["checkpoints"].get(str(n))
                if a is not None and b is not None:
                    d.append(a - b)
            mean, se, count = mean_se(d)
            entry[n] = {
                "mean": mean,
                "se": se,
                "n": count,
                "wins": sum(x > 0 for x in d),
                "losses": sum(x < 0 for x in d),
                "p": wilcoxon_p(d),
            }
        table[variant] = entry
    return table


# ---- report ----------------------------------------------------------------------------------


def _f(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.{digits}f}"


def _kwarg(x: Any) -> str:
    return x if isinstance(x, str) and x.startswith("Selector(") else json.dumps(x)


def _paired_cell(e: dict) -> str:
    if not e["n"]:
        return "n/a"
    return f"{e['mean']:+.3f} ± {_f(e['se'])} ({e['wins']}/{e['losses']}, p = {_f(e['p'])})"


def plot_setting(name: str, table: dict[str, dict], checkpoints: list[int], path: Path) -> None:
    """Alignment against N, one line per variant (error bars: SE), references dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 6))
    colours = plt.get_cmap("tab20").colors
    # spread the lines a little along N so that their error bars do not hide each other
    gap = min((b - a for a, b in zip(checkpoints, checkpoints[1:])), default=1.0)
    lines = len(table) + len(REFERENCE.get(name, {}))
    step = 0.4 * gap / max(lines - 1, 1)
    for k, (variant, entry) in enumerate(table.items()):
        ns = [n for n in checkpoints if entry[n][2] > 0]
        shift = (k - (lines - 1) / 2) * step
        ax.errorbar(
            [n + shift for n in ns],
            [entry[n][0] for n in ns],
            yerr=[0.0 if math.isnan(entry[n][1]) else entry[n][1] for n in ns],
            marker="o",
            capsize=3,
            color=colours[k % len(colours)],
            label=variant,
        )
    for j, ((label, ref), marker) in enumerate(zip(REFERENCE.get(name, {}).items(), "xv^")):
        ns = [n for n in checkpoints if n in ref]
        shift = (len(table) + j - (lines - 1) / 2) * step
        if ns:
            ax.errorbar(
                [n + shift for n in ns],
                [ref[n][0] for n in ns],
                yerr=[ref[n][1] for n in ns],
                linestyle="--",
                color="grey",
                alpha=0.7,
                marker=marker,
                capsize=2,
                label=f"reference: {label}",
            )
    ax.set_xticks(checkpoints)
    ax.set_xlabel("queries N")
    ax.set_ylabel("alignment  w_true . w_hat / |w_hat|")
    ax.set_title(f"{name}: alignment against queries (mean ± SE over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def describe(setting: dict[str, Any]) -> str:
    """A one-line description of a setting."""
    return (
        f"{setting['env'].upper()} d = {setting['dim']}, K = {setting['pool_size']:,} independent pairs "
        f"(pool seed {setting['pool_seed']}), b = {setting['batch_size']}, M = {setting['samples']}, "
        f"{setting['user']} user with beta {setting['user_beta']:g}, "
        f"N = {', '.join(map(str, setting['checkpoints']))}"
    ).replace(",000", " 000")


def write_report(
    out: str | os.PathLike,
    report_dir: str | os.PathLike,
    baseline: str = "se",
    command: str | None = None,
) -> Path:
    """Write ``same_work.md`` and one ``same_work_<setting>.png`` per setting into ``report_dir``.

    Returns:
        The Markdown file's path.
    """
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    runs = load_runs(out)
    lines = [
        "# Learner variants on the same work",
        "",
        "A paired comparison: under seed s every variant sees the same pool, the same `w_true`",
        "(a normal draw from `numpy.random.default_rng(1000 + s)`, normalised), the same random",
        "first batch (the learner's seed is s) and the same stream of user noise (the simulated",
        'user\'s seed is derived from s alone). Alignment is `w_true . w_hat / |w_hat|`; "±" is',
        "the standard error of the mean over seeds. Paired differences are variant minus",
        f"baseline (`{baseline}`) per seed; p is the two-sided Wilcoxon signed-rank test (zero",
        "differences dropped; 1 when all differences are 0); wins/losses count the seeds where the",
        "variant is above/below the baseline.",
        "",
        "Made with:",
        "",
        "```",
        command or "python experiments/same_work.py",
        "```",
        "",
    ]
    sweep_commands = sorted(
        {r.get("command") for v in runs.values() for s in v.values() for r in s.values()} - {None}
    )
    if sweep_commands and sweep_commands != [command]:
        lines += ["The runs were made with:", "", "```", *sweep_commands, "```", ""]
    variants_seen = order_variants({v for per in runs.values() for v in per})
    if variants_seen:
        lines += ["Variants (ActiveLearner keyword arguments beside the setting's):", ""]
        for v in variants_seen:
            r = next(iter(next(per[v] for per in runs.values() if v in per).values()))
            kw = r["config"]["learner"]
            args = ", ".join(f"{k}={_kwarg(x)}" for k, x in kw.items())
            lines.append(f"- `{v}`: {args or 'defaults'}")
        lines.append("")
    for sname in sorted(runs, key=lambda s: (s not in SETTINGS, s)):
        per = runs[sname]
        any_run = next(iter(next(iter(per.values())).values()))
        setting = any_run["config"]["setting"]
        cps = list(setting["checkpoints"])
        table = summary(per, cps)
        png = report_dir / f"same_work_{sname}.png"
        plot_setting(sname, table, cps, png)
        lines += [f"## {sname}", "", f"Setting: {describe(setting)}.", ""]
        lines += [
            "| variant | seeds | "
            + " | ".join(f"N = {n}" for n in cps)
            + " | ESS (last batch) | max R-hat | repeats asked | seconds per run |",
            "| --- | --- | " + " | ".join("---" for _ in cps) + " | --- | --- | --- | --- |",
        ]
        for v, e in table.items():
            cells = " | ".join(f"{_f(e[n][0])} ± {_f(e[n][1])}" for n in cps)
            lines.append(
                f"| `{v}` | {len(per[v])} | {cells} | {_f(e['ess'][0], 0)} | {_f(e['r_hat_max'])} | "
                f"{_f(e['repeats'][0], 1)} | {_f(e['seconds'][0], 1)} |"
            )
        lines += [
            "",
            f"![{sname}: alignment against N]({png.name})",
            "",
            "(In the plot the lines are spread a little along N so that their error bars stay apart;",
            "the reference figures are the grey dashed lines.)",
            "",
        ]
        diffs = paired(per, baseline, cps)
        if diffs:
            lines += [
                f"Paired differences against `{baseline}` (mean ± SE, wins/losses over seeds, Wilcoxon p):",
                "",
                "| variant | " + " | ".join(f"N = {n}" for n in cps) + " |",
                "| --- | " + " | ".join("---" for _ in cps) + " |",
            ]
            for v, e in diffs.items():
                cells = " | ".join(_paired_cell(e[n]) for n in cps)
                lines.append(f"| `{v}` | {cells} |")
            lines.append("")
        else:
            lines += [f"No paired differences: no `{baseline}` runs in {sname}.", ""]
        ref = REFERENCE.get(sname)
        if ref:
            lines += [
                f"Reference figures for {sname}, measured earlier with the peers' code (10 seeds, the",
                "same pools and `w_true`, not paired with the runs above; mean ± SE):",
                "",
                "| reference | " + " | ".join(f"N = {n}" for n in cps) + " |",
                "| --- | " + " | ".join("---" for _ in cps) + " |",
            ]
            for label, vals in ref.items():
                lines.append(
                    f"| {label} | "
                    + " | ".join(f"{vals[n][0]:.3f} ± {vals[n][1]:.3f}" if n in vals else "n/a" for n in cps)
                    + " |"
                )
            lines.append("")
    if not runs:
        lines += [f"No runs found under `{out}`.", ""]
    md = report_dir / "same_work.md"
    tmp = md.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, md)
    return md
