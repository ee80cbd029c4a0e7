"""A study on learned features: the scheduler drives the learned-features learner like any other.

``torchpref study create --features learned`` makes each participant's learner a
:class:`~torchpref.features.NeuralActiveLearner`; its batches are asked on their own (not
batched with others'), checkpointed after every batch and restored after a restart.
"""

from __future__ import annotations

import time

import pytest
import torch

pytest.importorskip("starlette", reason="the study server needs starlette (pip install 'torchpref[study]')")
from starlette.testclient import TestClient  # noqa: E402

from torchpref.features import NeuralActiveLearner  # noqa: E402
from torchpref.learner import Learner  # noqa: E402
from torchpref.study import Study  # noqa: E402
from torchpref.study.rounds import is_idle  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.server import create_app  # noqa: E402

from .test_study import answer_all, make_config  # noqa: E402

# the browser test's server serves this module's `study` fixture (`browser` is conftest's)
from .test_study_browser import server  # noqa: E402, F401


def learned_config(driver_pool, **kw):
    """The study tests' small Driver study (``test_study.make_config``) on learned features."""
    return make_config(driver_pool, **{"samples": 50, "features": "learned", **kw})


def test_a_study_on_learned_features_over_http_resumes_from_its_checkpoint(tmp_path, driver_pool):
    study, _ = Study.create(tmp_path / "s", learned_config(driver_pool), workers=1, progress=False)
    assert study.config.learner_options()["features"] == "learned"
    people = [study.add_participant() for _ in range(2)]
    # two participants: one batches alone beside the other
    with TestClient(create_app(study, "thread")) as client:
        seen = [
            answer_all(client, p["token"], choose=lambda q: ["left", "right"][q["answered"] % 2])
            for p in people
        ]
        assert client.app.rounds.wait_idle()
    assert [len(s) for s in seen] == [6, 6]
    for p, queries in zip(people, seen):
        assert len({q["query"] for q in queries}) == 6
        assert study.store.latest_checkpoint(p["participant"])[1] == 6  # kept after the last answer
    # a restart: the learner comes back from its checkpoint, not by replaying the log
    again = Study(study.directory)
    participant = again.store.participants()[0]
    learner, reason = again.learner_for(participant, again.store.queries(participant.id))
    assert reason is None and isinstance(learner, NeuralActiveLearner) and isinstance(learner, Learner)
    assert learner.num_answered == 6 and learner.num_pending == 0
    outcomes = [q.outcome for q in again.store.queries(participant.id)]
    assert learner.data()[1].tolist() == outcomes
    # and replaying the log gives the same learner state as the checkpoint
    replayed = again.replay_learner(participant, again.store.queries(participant.id))
    assert replayed.num_answered == 6
    assert torch.equal(replayed.data()[0], learner.data()[0])
    assert Scheduler(again)._learner(participant, again.store.queries(participant.id)).num_answered == 6


def test_create_refuses_unknown_features(driver_pool):
    with pytest.raises(ValueError, match=r"features must be one of task, learned(, \w+)*, got 'neural'"):
        learned_config(driver_pool, features="neural")


# ---- in a real browser: `torchpref study create --features learned`, then `study serve` --------


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A learned-features study made by the command line, and its one participant."""
    from .conftest import run_cli

    base = tmp_path_factory.mktemp("study_learned")
    pool, folder = base / "pool", base / "study"
    run_cli("pool", "--task", "driver", "--pairs-from", "6", "--seed", "0", "--out", str(pool))
    run_cli(
        "study", "create", str(folder), "--task", "driver", "--pool", str(pool), "--queries", "6",
        "--batch-size", "3", "--features", "learned", "--frames", "4", "--samples", "50", "--quiet",
        "--workers", "1",
    )  # fmt: skip
    return folder, Study(folder).add_participant("learned features")


def test_a_participant_answers_a_learned_features_study_in_the_browser(study, server, browser):  # noqa: F811
    from .test_study_browser import WAIT_MS, check_videos, next_query

    folder, participant = study
    assert Study(folder).config.features == "learned"
    page = browser.new_page(viewport={"width": 1100, "height": 760})
    page.set_default_timeout(WAIT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server + "/?token=" + participant["token"], wait_until="domcontentloaded")
    page.click("#btn-start")
    query, seen, asked = None, set(), []
    for i in range(6):
        query = next_query(page, query, seen)
        assert query is not None and page.text_content("#progress-text") == f"{i} of 6"
        check_videos(page)
        asked.append(query)
        page.click("#btn-left" if i % 2 else "#btn-right")
    assert next_query(page, query, seen) is None
    assert page.text_content("#done-text") == "Thank you — all 6 answers are saved."
    assert not errors, errors
    page.close()
    again = Study(folder)
    # the final checkpoint (the learner told the last answers) is stored by the server's round
    # worker after the page says done: wait for it, boundedly
    deadline = time.monotonic() + 60
    while not is_idle(again.store, again.config.queries) and time.monotonic() < deadline:
        time.sleep(0.05)
    p = again.store.participants()[0]
    queries = again.store.queries(p.id)
    assert sorted(q.id for q in queries) == sorted(asked) and all(q.answer is not None for q in queries)
    learner, reason = again.learner_for(p, queries)  # the checkpoint of the last batch
    assert reason is None and isinstance(learner, NeuralActiveLearner) and learner.num_answered == 6
