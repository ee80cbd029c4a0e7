"""The learners: one interface (:class:`Learner`), two learners, one loop, one file format family.

- :class:`ActiveLearner` learns ``w`` over the task's features (:mod:`.active`, saving in
  :mod:`.active_state`); :class:`~torchpref.features.NeuralActiveLearner` learns features too
  (:mod:`.neural`). :func:`make_learner` builds either from one recipe, a
  :class:`~torchpref.spec.LearnerSpec` (``ActiveLearner(pool, features=...)`` picks too).
- Both take their defaults and resolve their options in :mod:`.options`, hand out
  :class:`Batch` es and emit :class:`BatchRecord` s (:mod:`.records`), run one loop
  (:mod:`.loop`) and write and read self-checking files (:mod:`.files`; :func:`load_learner`
  in :mod:`.factory` picks the class a file was written by).
- :mod:`.batched` asks many learners at once (a population over one pool).
"""

from .active import ActiveLearner, load_checkpoint
from .active_state import SAVE_FORMAT, Checkpoint, read_checkpoint
from .factory import load_learner, make_learner, read_learner
from .files import file_format, read_learner_file, saved_user, write_learner_file
from .loop import run_batches
from .options import (
    BETA_SCORING,
    DEFAULT_BETA_PRIOR,
    NONBATCH,
    SCORING,
    Streams,
    check_beta_prior,
    default_batch_size,
    default_likelihood,
    default_objective,
    derive_seed,
    resolve_noise,
    resolve_selector,
)
from .protocol import Learner
from .records import Batch, BatchRecord

__all__ = [
    "BETA_SCORING",
    "DEFAULT_BETA_PRIOR",
    "NONBATCH",
    "SAVE_FORMAT",
    "SCORING",
    "ActiveLearner",
    "Batch",
    "BatchRecord",
    "Checkpoint",
    "Learner",
    "Streams",
    "check_beta_prior",
    "default_batch_size",
    "default_likelihood",
    "default_objective",
    "derive_seed",
    "file_format",
    "load_checkpoint",
    "load_learner",
    "make_learner",
    "read_checkpoint",
    "read_learner",
    "read_learner_file",
    "resolve_noise",
    "resolve_selector",
    "run_batches",
    "saved_user",
    "write_learner_file",
]
