"""The parsers import nothing heavy: their names and defaults agree with the registries."""

import inspect
import subprocess
import sys
import time

import pytest

from torchpref.cli import names


def test_each_listed_name_is_its_registry_s():
    from torchpref.envs import TASKS, VARIABLE_DIM
    from torchpref.features import FEATURE_NETS
    from torchpref.likelihood import NOISE_MODELS
    from torchpref.objectives import OBJECTIVES
    from torchpref.posterior import SAMPLERS
    from torchpref.posterior.base import PRIORS
    from torchpref.selectors import SELECTORS
    from torchpref.users import USERS

    for listed, registry in [(names.TASKS, TASKS), (names.NOISE_MODELS, NOISE_MODELS),
                             (names.OBJECTIVES, OBJECTIVES), (names.SAMPLERS, SAMPLERS),
                             (names.SELECTORS, SELECTORS), (names.USERS, USERS),
                             (names.FEATURE_NETS, FEATURE_NETS)]:  # fmt: skip
        assert listed.names() == registry.names(), f"update torchpref/cli/names.py for the {registry.kind}s"
    assert tuple(names.PRIORS) == tuple(PRIORS)
    assert names.VARIABLE_DIM == VARIABLE_DIM


def test_defaults_and_constants_are_the_learner_s():
    import torchpref.learner as learner

    params = inspect.signature(learner.ActiveLearner).parameters
    plain = (str, int, float, type(None))
    literal = {k: p.default for k, p in params.items() if isinstance(p.default, plain)}
    read = names.learner_defaults()
    assert {k: read[k] for k in literal} == literal
    assert names.NONBATCH == learner.NONBATCH and tuple(names.SCORING) == tuple(learner.SCORING)
    for selector in [*names.SELECTORS, names.NONBATCH]:
        assert names.default_batch_size(selector) == learner.default_batch_size(selector)
    for likelihood in [None, *names.NOISE_MODELS]:
        assert names.default_objective(likelihood) == learner.default_objective(likelihood)
    if hasattr(learner, "DEFAULT_BETA_PRIOR"):
        assert tuple(names.DEFAULT_BETA_PRIOR) == tuple(learner.DEFAULT_BETA_PRIOR)


def test_building_every_parser_imports_neither_torch_nor_numpy():
    code = (
        "import sys\nfrom torchpref.cli import build_parser\nbuild_parser()\n"
        "print(sorted(m for m in ('torch', 'numpy', 'scipy', 'mujoco') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "args, status, text",
    [
        (["--version"], 0, "torchpref "),
        (["run", "--queris", "20"], 2, "error: unrecognized arguments: --queris"),
        (["run", "--help"], 0, "usage: torchpref run"),
    ],
)
def test_quick_answers_take_under_a_second_in_a_fresh_process(args, status, text):
    # the bound for a fresh process (it took 3.6 to 6.3 s while the parser imported torch);
    # about 0.2 s here, so a shared CPU leaves a wide margin
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "torchpref.cli", *args], capture_output=True, text=True,
                             timeout=60)  # fmt: skip
        best = min(best, time.perf_counter() - start)
        assert out.returncode == status and text in out.stdout + out.stderr, out.stderr
    assert best < 1.0, f"torchpref {' '.join(args)} took {best:.2f} s"
