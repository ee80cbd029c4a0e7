"""The parsers import nothing heavy: their names and defaults agree with the registries."""

import inspect
import json
import os
import subprocess
import sys
import time

import pytest

from torchpref.cli import names

from .conftest import run_fresh

REGISTRIES = {
    "TASKS": "torchpref.envs", "NOISE_MODELS": "torchpref.likelihood", "OBJECTIVES": "torchpref.objectives",
    "SAMPLERS": "torchpref.posterior", "SELECTORS": "torchpref.selectors", "USERS": "torchpref.users",
    "FEATURE_NETS": "torchpref.features",
}  # fmt: skip


def test_each_listed_name_is_its_registry_s():
    # in a fresh process: the built-in names only (tests may register more in this one)
    code = (
        "import importlib, json\n"
        + "\n".join(
            f"print(json.dumps([{name!r}, importlib.import_module({module!r}).{name}.names()]))"
            for name, module in REGISTRIES.items()
        )
        + "\nfrom torchpref.envs import VARIABLE_DIM\nfrom torchpref.posterior.base import PRIORS\n"
    )
    code += "print(json.dumps(['VARIABLE_DIM', VARIABLE_DIM]))\nprint(json.dumps(['PRIORS', list(PRIORS)]))"
    out = run_fresh(code)  # a fork of a process that has imported torch only: no test registrations
    assert out.returncode == 0, out.stderr
    for line in out.stdout.splitlines():
        name, registered = json.loads(line)
        listed = getattr(names, name)  # the built-in names, not this process's registrations
        listed = sorted(listed) if isinstance(listed, names.Names) else listed
        assert (list(listed) if name != "VARIABLE_DIM" else listed) == registered, (
            f"update torchpref/cli/names.py: {name}"
        )


def test_a_name_registered_at_run_time_joins_the_built_in_ones():
    from torchpref.selectors import SELECTORS

    SELECTORS.add("zz_first_b", lambda psi, values, b, **kw: values.topk(b).indices)
    try:
        assert names.SELECTORS.names()[-1] == "zz_first_b"
    finally:
        del SELECTORS._entries["zz_first_b"]
    assert "zz_first_b" not in names.SELECTORS.names()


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
    # The bound (3.6 to 6.3 s while the parser imported torch). Counted in CPU seconds
    # of the process (about 0.2 s here), which other programs on a shared CPU do not inflate as
    # they do the wall clock; the wall time is in the message.
    best_cpu, best_wall = float("inf"), float("inf")
    for _ in range(3):
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "torchpref.cli", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)  # fmt: skip
        out = proc.stdout.read()
        _, code, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(code)
        best_wall = min(best_wall, time.perf_counter() - start)
        best_cpu = min(best_cpu, usage.ru_utime + usage.ru_stime)
        assert proc.returncode == status and text in out, out
    assert best_cpu < 1.0, f"torchpref {' '.join(args)}: {best_cpu:.2f} s of CPU ({best_wall:.2f} s wall)"
