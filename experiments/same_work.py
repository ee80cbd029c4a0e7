"""Paired comparison of learner variants on the same work: same pool, w_true, first batch, noise.

The experiment (its settings, variants, pairing and report) is described and implemented in
``torchpref.reproduce.same_work`` (the runs) and ``torchpref.reproduce.same_work_report`` (the
report); this script is their command line, and its names are theirs. Each run writes
``<out>/<setting>/<variant>/seed_<s>.json`` atomically; a stopped sweep picks up where it stopped::

    python experiments/same_work.py --settings S2,S3 --seeds 10 --workers 2
    python experiments/same_work.py --report-only            # rebuild the report from the JSON
    python experiments/same_work.py --quick --seeds 2        # smoke run: tiny pools and M
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from torchpref.reproduce.same_work import (  # noqa: F401 (the harness's names, as before the move)
    COMMON,
    IG,
    PAPER,
    REPEATS,
    SETTINGS,
    SPHERE,
    VARIANTS,
    jsonable,
    load_pool,
    parse_seeds,
    plan,
    quick_settings,
    recorded_learner,
    result_path,
    run_config,
    run_one,
    sweep,
    user_seed,
    variant_spec,
    w_true_for,
    write_json_atomic,
)
from torchpref.reproduce.same_work_report import (  # noqa: F401
    REFERENCE,
    describe,
    load_runs,
    mean_se,
    order_variants,
    paired,
    plot_setting,
    summary,
    wilcoxon_p,
    write_report,
)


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
    md = write_report(out, report_dir, baseline=a.baseline, command=command)
    print(md.read_text())
    print(f"report: {md}", file=sys.stderr)
    return 1 if not a.report_only and result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
