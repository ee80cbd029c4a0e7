"""Summary statistics shared by the experiment scripts."""

from __future__ import annotations

import math


def alignment_at(runs: list[dict], n: int) -> dict | None:
    """Mean, sd, standard error and count of the runs' alignment after ``n`` queries
    (``None`` if no run reached ``n``)."""
    vals = [r["alignment"][r["queries"].index(n)] for r in runs if n in r["queries"]]
    if not vals:
        return None
    mean = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / max(len(vals) - 1, 1))
    return {"mean": mean, "sd": sd, "se": sd / math.sqrt(len(vals)), "runs": len(vals)}
