"""Many learners' next batches at once: kept for imports; the code is in :mod:`torchpref.learner.batched`."""

from .learner.batched import SAMPLE_GROUP, ask_together, draw_posteriors, score_together

__all__ = ["SAMPLE_GROUP", "ask_together", "draw_posteriors", "score_together"]
