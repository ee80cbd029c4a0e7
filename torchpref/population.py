"""Many learners' next batches at once: kept for imports; the code is in :mod:`torchpref.learner.batched`."""

from .learner.batched import (
    POPULATION_PRESETS,
    SAMPLE_GROUP,
    PopulationScoring,
    ask_together,
    draw_posteriors,
    score_approximately,
    score_together,
)

__all__ = [
    "POPULATION_PRESETS",
    "SAMPLE_GROUP",
    "PopulationScoring",
    "ask_together",
    "draw_posteriors",
    "score_approximately",
    "score_together",
]
