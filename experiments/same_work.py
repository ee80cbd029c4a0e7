"""Paired comparison of learner variants on the same work: same pool, w_true, first batch, noise.

Two LDS settings, b = 10, M = 1000, a noisy softmax user with beta 1:

* S2: d = 4, K = 50 000 independent pairs (pool seed 0), N = 50, 100, 150, 200;
* S3: d = 6, K = 20 000 (pool seed 0), N = 20, 50, 80, 100.

Under seed s every variant sees the same pool, the same ``w_true`` (drawn from
``numpy.random.default_rng(1000 + s)``, normalised), the same random first batch (the learner's
seed is s) and the same stream of user noise (the user's seed is derived from s alone), so the
variants' differences under a seed are paired and tested with the Wilcoxon signed-rank test.

Each run writes ``<out>/<setting>/<variant>/seed_<s>.json`` atomically; a stopped sweep picks up
where it stopped (existing files are kept). The report (tables, paired differences, one plot per
setting) goes to ``docs/results/``::

    python experiments/same_work.py --settings S2,S3 --seeds 10 --workers 2
    python experiments/same_work.py --report-only            # rebuild the report from the JSON
    python experiments/same_work.py --quick --seeds 2        # smoke run: tiny pools and M

Variants that set ``prior`` are skipped, with a message, while ``ActiveLearner`` takes no
``prior`` argument.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import shlex
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np

# ---- the work --------------------------------------------------------------------------------

COMMON = {
    "env": "lds",
    "batch_size": 10,
    "samples": 1000,
    "user": "softmax",
    "user_beta": 1.0,
    "pool_seed": 0,
}

SETTINGS: dict[str, dict[str, Any]] = {
    "S2": {**COMMON, "dim": 4, "pool_size": 50_000, "checkpoints": [50, 100, 150, 200]},
    "S3": {**COMMON, "dim": 6, "pool_size": 20_000, "checkpoints": [20, 50, 80, 100]},
}


def quick_settings() -> dict[str, dict[str, Any]]:
    """The settings with tiny pools and M, for a smoke run (same checkpoints)."""
    return {name: {**cfg, "pool_size": 1_000, "samples": 100} for name, cfg in SETTINGS.items()}


def _dpp_bandwidth(bandwidth: float):
    from torchpref.selectors import Selector

    return Selector("dpp", bandwidth=bandwidth)


IG = {"objective": "information_gain", "likelihood": "softmax"}
# The paper's configuration, named explicitly: the learner's own defaults are information gain
# under softmax, so a variant that left them out would silently be IG.
PAPER = {"objective": "volume_removal", "likelihood": "paper"}
SPHERE = {"prior": "sphere"}
REPEATS = {"allow_repeats": True}

# name -> ActiveLearner keyword arguments. A value ("selector", name, options) is built into a
# torchpref.selectors.Selector inside the worker (the DPP bandwidth variants).
# The DPP's default bandwidth is the median nearest-neighbour distance within its top-200
# shortlist (about 0.3 for S2 and 0.9 for S3 late in a run, where the shortlist's median pairwise
# distance is about 3.4 in both): bandwidth 1 is a fixed, moderately wider kernel, bandwidth 3
# about the shortlist's typical pairwise distance (strong diversity).
VARIANTS: dict[str, dict[str, Any]] = {
    "random": {"selector": "random", **PAPER},
    "random_softmax": {"selector": "random", "likelihood": "softmax"},
    "random_softmax_sphere": {"selector": "random", "likelihood": "softmax", **SPHERE},
    "se": {**PAPER},
    "se_repeats": {**PAPER, **REPEATS},
    "se_sphere": {**PAPER, **SPHERE},
    "se_sphere_repeats": {**PAPER, **SPHERE, **REPEATS},
    "se_softmax_ig": {**IG},
    "se_softmax_ig_sphere": {**IG, **SPHERE},
    "se_softmax_ig_repeats": {**IG, **REPEATS},
    "dpp": {"selector": "dpp", **PAPER},
    "dpp_repeats": {"selector": "dpp", **PAPER, **REPEATS},
    "dpp_ig": {"selector": "dpp", **IG},
    "dpp_ig_repeats": {"selector": "dpp", **IG, **REPEATS},
    "dpp_ig_sphere": {"selector": "dpp", **IG, **SPHERE},
    "dpp_ig_sphere_repeats": {"selector": "dpp", **IG, **SPHERE, **REPEATS},
    "dpp_bw1": {"selector": ("selector", "dpp", {"bandwidth": 1.0}), **PAPER},
    "dpp_bw3": {"selector": ("selector", "dpp", {"bandwidth": 3.0}), **PAPER},
}

# Measured earlier with the peers' code: 10 seeds, the same pools and w_true, not paired with ours.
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


def accepts_prior() -> bool:
    """Whether this torchpref's ActiveLearner takes a ``prior`` argument."""
    from torchpref import ActiveLearner

    return "prior" in inspect.signature(ActiveLearner).parameters


def usable_variants(variants: dict[str, dict]) -> tuple[dict[str, dict], list[str]]:
    """The variants this torchpref can run, and the names of those it cannot (they need ``prior``)."""
    if accepts_prior():
        return dict(variants), []
    skipped = [name for name, kw in variants.items() if "prior" in kw]
    return {n: kw for n, kw in variants.items() if n not in skipped}, skipped


def w_true_for(seed: int, dim: int) -> np.ndarray:
    """``w_true`` of seed s: a normal draw from ``default_rng(1000 + s)``, normalised."""
    w = np.random.default_rng(1000 + seed).normal(size=dim)
    return w / np.linalg.norm(w)


def user_seed(seed: int) -> int:
    """The user's noise seed under seed s (the same for every variant)."""
    from torchpref.learner import derive_seed

    return derive_seed(seed, "user")


def jsonable(value: Any) -> Any:
    """A JSON-able description of a variant's keyword value."""
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, tuple) and len(value) == 3 and value[0] == "selector":  # a Selector spec
        options = "".join(f", {k}={v!r}" for k, v in value[2].items())
        return f"Selector({value[1]!r}{options})"
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return repr(value)


def build_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """A variant's ActiveLearner keyword arguments, with Selector specs built."""
    out = dict(kwargs)
    sel = out.get("selector")
    if isinstance(sel, tuple) and len(sel) == 3 and sel[0] == "selector":
        from torchpref.selectors import Selector

        out["selector"] = Selector(sel[1], **sel[2])
    return out


def run_config(setting: dict[str, Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """What a run's result depends on (kept in its JSON, compared when a sweep resumes)."""
    return {"setting": jsonable(setting), "learner": jsonable(kwargs)}


def result_path(out: str | os.PathLike, setting: str, variant: str, seed: int) -> Path:
    """Where the run (setting, variant, seed) keeps its JSON."""
    return Path(out) / setting / variant / f"seed_{seed}.json"


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


_POOLS: dict[tuple, Any] = {}  # per-process cache of loaded pools


def load_pool(setting: dict[str, Any], progress: bool = False):
    """The setting's pool, from torchpref's pool cache (built there the first time)."""
    from torchpref import envs
    from torchpref.pool import cached_pool

    key = (setting["env"], setting["dim"], setting["pool_size"], setting["pool_seed"])
    if key not in _POOLS:
        task = envs.make(setting["env"], dim=setting["dim"])
        _POOLS[key] = cached_pool(task, setting["pool_size"], setting["pool_seed"], progress=progress)[0]
    return _POOLS[key]


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Run one (setting, variant, seed) and write its JSON; returns the result."""
    import torch

    from torchpref import ActiveLearner, SimulatedUser

    setting, seed = job["setting"], job["seed"]
    pool = load_pool(setting)
    w_true = torch.tensor(w_true_for(seed, setting["dim"]), dtype=torch.float32)
    user = SimulatedUser(w_true, kind=setting["user"], beta=setting["user_beta"], seed=user_seed(seed))
    learner = ActiveLearner(
        pool,
        batch_size=setting["batch_size"],
        num_samples=setting["samples"],
        w_true=w_true,
        seed=seed,
        workers=1,
        **build_kwargs(job["kwargs"]),
    )
    start = time.perf_counter()
    records = learner.run(user, max(setting["checkpoints"]))
    seconds = time.perf_counter() - start
    queries = [r.queries for r in records]
    indices = [i for r in records for i in r.indices]
    seen: set[int] = set()
    repeats = 0
    for i in indices:
        repeats += i in seen
        seen.add(i)
    last = records[-1].diagnostics
    result = {
        "setting": job["setting_name"],
        "variant": job["variant"],
        "seed": seed,
        "config": run_config(setting, job["kwargs"]),
        "checkpoints": {str(n): records[queries.index(n)].alignment for n in setting["checkpoints"]},
        "queries": queries,
        "alignment": [r.alignment for r in records],
        "ess": last.get("ess", math.nan),
        "r_hat": last.get("r_hat", math.nan),
        "diagnostics": last,
        "asked": len(indices),
        "repeats": repeats,
        "indices": indices,
        "seconds": seconds,
        "sample_seconds": sum(r.sample_seconds for r in records),
        "select_seconds": sum(r.select_seconds for r in records),
        "command": job.get("command"),
    }
    write_json_atomic(Path(job["path"]), result)
    return result


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def _safe_run(job: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    try:
        run_one(job)
        return job, None
    except Exception:
        return job, traceback.format_exc()


def plan(
    settings: dict[str, dict],
    variants: dict[str, dict],
    seeds: list[int],
    out: str | os.PathLike,
    command: str | None = None,
) -> tuple[list[dict], int]:
    """The runs still to do, and how many are done already.

    Raises:
        SystemExit: a JSON already there was made under another configuration.
    """
    todo, done = [], 0
    for sname, setting in settings.items():
        for vname, kwargs in variants.items():
            for seed in seeds:
                path = result_path(out, sname, vname, seed)
                if path.exists():
                    old = json.loads(path.read_text()).get("config")
                    if old != run_config(setting, kwargs):
                        raise SystemExit(
                            f"{path} was made under another configuration; use another --out or remove it"
                        )
                    done += 1
                    continue
                todo.append(
                    {
                        "setting_name": sname,
                        "setting": setting,
                        "variant": vname,
                        "kwargs": kwargs,
                        "seed": seed,
                        "path": str(path),
                        "command": command,
                    }
                )
    return todo, done


def sweep(
    settings: dict[str, dict],
    variants: dict[str, dict],
    seeds: list[int],
    out: str | os.PathLike,
    workers: int = 2,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Run every missing (setting, variant, seed); existing JSON files are kept.

    ``workers > 1`` runs them in spawned processes (one torch thread each); 1 runs them here.

    Returns:
        ``{"ran": int, "existing": int, "skipped_variants": [...], "failed": [(job, traceback)]}``.
    """
    import torch
    from tqdm import tqdm

    runnable, skipped = usable_variants(variants)
    if skipped:
        print(
            f"skipping {', '.join(skipped)}: this ActiveLearner takes no prior= argument yet",
            file=sys.stderr,
        )
    todo, existing = plan(settings, runnable, seeds, out, command)
    for setting in settings.values():  # build or load each pool once, before the workers need it
        load_pool(setting, progress=progress)
    failed = []
    bar = tqdm(total=len(todo), desc="runs", disable=not progress, initial=0)
    if workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers, initializer=_worker_init) as p:
            for job, err in p.imap_unordered(_safe_run, todo):
                if err:
                    failed.append((job, err))
                bar.update()
    else:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for job in todo:
                job, err = _safe_run(job)
                if err:
                    failed.append((job, err))
                bar.update()
        finally:
            torch.set_num_threads(threads)
    bar.close()
    for job, err in failed:
        print(f"FAILED {job['setting_name']}/{job['variant']}/seed_{job['seed']}:\n{err}", file=sys.stderr)
    return {
        "ran": len(todo) - len(failed),
        "existing": existing,
        "skipped_variants": skipped,
        "failed": failed,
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
    skipped: list[str] | None = None,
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
    if skipped:
        names = ", ".join(f"`{s}`" for s in skipped)
        lines += [f"Not run (this ActiveLearner takes no `prior` argument): {names}.", ""]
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


# ---- command line ----------------------------------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """``"10"``: seeds 0..9; ``"3-7"``: 3..7 inclusive; ``"0,4,9"``: those seeds."""
    text = text.strip()
    if "," in text:
        return sorted({int(s) for s in text.split(",") if s.strip()})
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return list(range(int(text)))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--settings", default="S2,S3", help=f"from {', '.join(SETTINGS)}")
    p.add_argument("--variants", default="all", help=f"comma-separated, from {', '.join(VARIANTS)}")
    p.add_argument("--seeds", default="10", help="a count (10: seeds 0-9), a range (3-7) or a list (0,4)")
    p.add_argument(
        "--out", default=None, help="runs folder (default runs/same_work, --quick: runs/same_work_quick)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--baseline", default="se")
    p.add_argument("--report-dir", default=None, help="default docs/results (--quick: <out>/report)")
    p.add_argument("--report-only", action="store_true", help="rebuild the report from the JSON files")
    p.add_argument("--quick", action="store_true", help="tiny pools and M, for a smoke run")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    out = a.out or ("runs/same_work_quick" if a.quick else "runs/same_work")
    report_dir = a.report_dir or (str(Path(out) / "report") if a.quick else "docs/results")
    all_settings = quick_settings() if a.quick else SETTINGS
    names = [s.strip() for s in a.settings.split(",") if s.strip()]
    unknown = [s for s in names if s not in all_settings]
    vnames = (
        list(VARIANTS) if a.variants == "all" else [v.strip() for v in a.variants.split(",") if v.strip()]
    )
    unknown += [v for v in vnames if v not in VARIANTS]
    if unknown:
        p.error(f"unknown setting(s)/variant(s): {', '.join(unknown)}")
    settings = {s: all_settings[s] for s in names}
    variants = {v: VARIANTS[v] for v in vnames}
    command = (
        "python experiments/same_work.py " + shlex.join(argv) if argv else "python experiments/same_work.py"
    )
    _, skipped = usable_variants(variants)
    if not a.report_only:
        result = sweep(
            settings,
            variants,
            parse_seeds(a.seeds),
            out,
            workers=a.workers,
            progress=not a.no_progress,
            command=command,
        )
        print(
            f"{result['ran']} runs done, {result['existing']} already there, {len(result['failed'])} failed",
            file=sys.stderr,
        )
    md = write_report(out, report_dir, baseline=a.baseline, command=command, skipped=skipped)
    print(md.read_text())
    print(f"report: {md}", file=sys.stderr)
    return 1 if not a.report_only and result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
