"""The ``>>>`` examples in the public modules' docstrings run, and each public entry point has one.

Every module listed here is run with :func:`doctest.testmod`; ``MIN_EXAMPLES`` is the number of
examples a module must at least hold (so deleting an entry point's example fails here too).
"""

import doctest
import importlib

import pytest

# module -> the least number of examples it must run (0: collected, none required yet)
MIN_EXAMPLES = {
    "torchpref.objectives": 2,  # VolumeRemoval, InformationGain
    "torchpref.pool": 0,  # the package: its names come from the modules below
    "torchpref.pool.query_pool": 4,  # QueryPool, QueryPool.sample, QueryPool.build, from_features
    "torchpref.pool.layout": 1,  # verify_pool
    "torchpref.pool.simulate": 2,  # trajectory_bytes, record_trajectories
    "torchpref.pool.format": 1,  # content_hash
    "torchpref.workers": 1,  # run_processes
    "torchpref.atomic": 1,  # write_bytes
    "torchpref.parallel": 1,  # map_rows
    "torchpref.resources": 1,
    "torchpref.learner": 0,  # the package: its names come from the modules below
    "torchpref.learner.active": 4,  # ActiveLearner (run, then ask / tell)
    "torchpref.learner.active_state": 1,  # ActiveLearner.save
    "torchpref.learner.options": 3,  # default_objective, default_likelihood, check_beta_prior
    "torchpref.learner.batched": 1,  # ask_together
    "torchpref.learner.files": 1,  # tensor_digest
    "torchpref.learner.neural": 1,  # NeuralActiveLearner
    "torchpref.users": 2,  # SimulatedUser
    "torchpref.selectors": 2,  # select
    "torchpref.registry": 2,  # Registry
    "torchpref.envs": 2,  # envs.make
    "torchpref.callbacks": 2,  # Callback, check_callbacks
    "torchpref.likelihood": 2,  # make_noise_model, answer_probability
    "torchpref.posterior": 0,
    "torchpref.posterior.base": 1,  # make_sampler
    "torchpref.posterior.samples": 2,  # beta_summary, stack_samples
    "torchpref.posterior.adaptive_metropolis": 2,
    "torchpref.posterior.nuts": 1,
    "torchpref.posterior.diagnostics": 0,
    "torchpref.study.schema": 1,  # outcome_of
    "torchpref.study.store": 1,  # Store
    "torchpref.study.scheduler": 1,  # RoundTimes.fit
    "torchpref.study.clips": 6,
}

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


@pytest.mark.parametrize("name", sorted(MIN_EXAMPLES))
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=FLAGS, verbose=False, report=True)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {name} failed (see above)"
    assert result.attempted >= MIN_EXAMPLES[name], (
        f"{name} ran {result.attempted} examples, expected at least {MIN_EXAMPLES[name]}"
    )
