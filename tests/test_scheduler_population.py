"""A study's population setting: new studies approximate, old ones stay exact, and the log replays."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx2")

from torchpref.errors import StudyError, ValidationError  # noqa: E402
from torchpref.population import PopulationScoring  # noqa: E402
from torchpref.study import Study, StudyConfig  # noqa: E402
from torchpref.study.config import POPULATION  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402

from .test_study import make_config  # noqa: E402
from .test_study_heal import answer  # noqa: E402


def config_of(driver_pool, **kw):
    return make_config(driver_pool, **{"queries": 9, "clips": False, **kw})


def test_a_new_study_takes_the_default_and_a_stored_one_without_it_is_exact(driver_pool):
    config = config_of(driver_pool)
    assert config.population == POPULATION
    assert config.population_scoring() == PopulationScoring.from_text(POPULATION)
    assert not config.population_scoring().exact
    stored = json.loads(config.to_json())
    del stored["population"]  # a study created before the setting existed
    assert StudyConfig.from_json(json.dumps(stored)).population_scoring().exact
    assert StudyConfig.from_json(config.to_json()).population == POPULATION


def test_a_bad_population_setting_is_one_line(driver_pool):
    with pytest.raises(ValidationError, match="population scoring 'fast please'") as info:
        config_of(driver_pool, population="fast please")
    assert "\n" not in str(info.value)
    stored = json.loads(config_of(driver_pool).to_json())
    stored["population"] = 3
    with pytest.raises(StudyError, match="population is 3"):
        StudyConfig.from_json(json.dumps(stored))


def test_the_rounds_use_the_setting_and_the_log_replays_under_it(driver_pool, tmp_path):
    config = config_of(driver_pool, population="samples=50")
    study, _ = Study.create(tmp_path / "study", config, workers=1, progress=False)
    assert Scheduler(study).population == PopulationScoring(samples=50)
    p = study.add_participant()
    answer(study, p["token"])
    participant = study.store.participant(p["participant"])
    learning = [q for q in study.store.queries(participant.id) if q.repeat_of is None]
    assert len(learning) == 9
    restored, reason = study.learner_for(participant, learning)
    assert reason is None
    replayed = study.replay_learner(participant, learning)  # asks every batch again, with samples=50
    a, b = restored.state_dict(), replayed.state_dict()
    assert a["chain.samples"].shape[0] == 50  # the rounds drew 50 samples, not the learner's 100
    assert sorted(k for k in a if hasattr(a[k], "shape")) == sorted(k for k in b if hasattr(b[k], "shape"))
    for key, value in a.items():
        if hasattr(value, "shape"):
            assert value.equal(b[key]), key
