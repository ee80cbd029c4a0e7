"""A learner's options: defaults, how each is resolved and checked, and its named random streams.

Both learners (the task's features and learned ones) take their defaults, resolve their
selector and noise model, and derive their random streams here; the rules the options must
fit are :mod:`torchpref.spec`'s, which these resolutions call on what they are given.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import TorchprefTypeError, UnsupportedError, ValidationError
from ..likelihood import NoiseModel, make_noise_model
from ..objectives import Objective, objective_factory, objective_name
from ..posterior import Sampler, make_sampler
from ..posterior.base import check_prior
from ..selectors import Selector
from ..spec import (  # noqa: F401 (BETA_SCORING, NONBATCH, SCORING, default_batch_size: the learners')
    BETA_SCORING,
    NONBATCH,
    SCORING,
    check_component_options,
    check_delta,
    check_objective_likelihood,
    check_person_model,
    default_batch_size,
    infers_beta,
)
from ..spec import default_objective as _default_objective_named


def derive_seed(seed: int, stream: str) -> int:
    """A seed for one named random stream of a run (sampler, selector, ...)."""
    words = [int(seed), *stream.encode()]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> np.uint64(1))


def default_objective(likelihood: str | NoiseModel | None) -> str:
    """The objective a run uses unless given: it follows the noise model.

    Information gain under Bradley-Terry learns best in the paper's setting (a noisy softmax
    user; measured in ``docs/results/same_work.md``), so it is the default; asking for the
    paper's likelihood gives the paper's volume removal, its exact configuration.

    >>> default_objective(None), default_objective("softmax"), default_objective("paper")
    ('information_gain', 'information_gain', 'volume_removal')
    >>> default_objective("weak")  # volume removal has no form for tie answers
    'information_gain'

    """
    return _default_objective_named(likelihood.name if isinstance(likelihood, NoiseModel) else likelihood)


def default_likelihood(objective: str | type[Objective] | Callable[..., Objective]) -> str:
    """The noise model an objective implies: its class's ``default_likelihood``.

    ``"softmax"`` for information gain (a proper distribution over the answers), the paper's
    ``"paper"`` for volume removal.

    >>> default_likelihood("information_gain"), default_likelihood("volume_removal")
    ('softmax', 'paper')
    """
    cls = objective_factory(objective)[1]
    return cls.default_likelihood if cls is not None else "paper"


def resolve_selector(
    selector, prefilter: int | None, options: Mapping[str, Any] | None = None
) -> Selector | None:
    """The run's selector object (``None`` for the non-batch method).

    ``options``: the selector's own keyword options, for a selector given by name
    (:func:`~torchpref.spec_rules.check_component_options`; a ``Selector`` carries its own).
    """
    if isinstance(selector, Selector):
        for given, what in ((prefilter, "prefilter"), (options, "selector_options")):
            if given is not None:
                raise UnsupportedError(
                    f"{what}={given!r} given beside {selector!r}; set it on the Selector instead"
                )
        return selector
    if isinstance(selector, str):
        options = check_component_options("selector", selector, options, term="selector")
    elif options is not None:
        options = check_component_options("selector", None, options, term="selector")
    if selector == NONBATCH:
        return None
    if isinstance(selector, str) or callable(selector):
        return Selector(selector, prefilter=prefilter, **(options or {}))
    raise TorchprefTypeError(
        f"selector must be a Selector, a selector function or a registry name, got {type(selector).__name__}"
    )


def resolve_noise(
    likelihood, beta: float, delta: float | None, sampler, objective, objective_class
) -> NoiseModel:
    """The run's one noise model, checked against the objective (the rules of :mod:`torchpref.spec`)."""
    check_delta(delta, likelihood)
    if isinstance(likelihood, NoiseModel):
        noise = likelihood
    elif likelihood is None and isinstance(sampler, Sampler):
        noise = sampler.noise
    elif likelihood is None:
        noise = make_noise_model(default_likelihood(objective), beta)
    elif isinstance(likelihood, str):
        noise = make_noise_model(likelihood, beta, **({} if delta is None else {"delta": delta}))
    else:
        raise TorchprefTypeError(
            f"likelihood must be a name, a NoiseModel or None, got {type(likelihood).__name__}"
        )
    supported = getattr(objective_class, "likelihoods", None)
    name = objective_name(objective_class, objective_class)
    check_objective_likelihood(name, noise.name, None if supported is None else tuple(supported))
    return noise


# (median / reference_beta(pool), sd of log beta), settled on a grid: docs/results/person_model.md
DEFAULT_BETA_PRIOR = (3.0, 1.5)


def check_beta_prior(prior: Sequence[float]) -> tuple[float, float]:
    """``(median, sigma)`` of an inferred beta's prior, both positive numbers.

    >>> check_beta_prior([3, 1.5])
    (3.0, 1.5)
    """
    if isinstance(prior, Tensor):
        prior = prior.tolist()
    return check_person_model(None, prior, None, None)


def resolve_prior(prior: str | None, beta: float | None, likelihood: object, sampler: object) -> str | None:
    """The prior a learner asks its sampler for: ``"scaled"`` where beta is left to infer.

    ``None`` keeps a sampler object's own prior (or, with a fixed beta, the sampler's default).
    The paper's likelihood does not sum to 1 over the answers, so it cannot carry an inferred
    beta: with it an unset beta is the paper's fixed 1.
    """
    if prior is not None:
        check_prior(prior)
        check_person_model(beta, None, prior, None)
        return prior
    if beta is not None or isinstance(likelihood, NoiseModel) or isinstance(sampler, Sampler):
        return None
    return "scaled" if infers_beta(None, None, likelihood) else None


def resolve_sampler(
    sampler,
    prior: str | None,
    d: int,
    noise: NoiseModel,
    device: torch.device,
    scale: dict[str, float],
    own: Mapping[str, Any] | None = None,
) -> Sampler:
    """The run's sampler object, under the run's noise model ``noise``, dimension, device and prior.

    ``scale``: the options of an inferred beta's prior (``beta_median``, ``beta_sigma``) for a
    sampler made here under prior ``"scaled"``. ``own``: the sampler class's own keyword options
    (:func:`~torchpref.spec_rules.check_component_options`), for a sampler given by name or class.
    """
    if own is not None:
        if isinstance(sampler, Sampler):
            raise UnsupportedError(
                f"sampler_options={dict(own)!r} given beside {sampler!r}; set them on the sampler instead"
            )
        name = sampler if isinstance(sampler, str) else getattr(sampler, "name", None)
        own = check_component_options("sampler", name, own)
    options = {} if prior is None else {"prior": check_prior(prior)}
    options.update(own or {})
    if prior == "scaled" and not isinstance(sampler, Sampler):
        options.update(scale)
    if isinstance(sampler, str):
        return make_sampler(sampler, d, likelihood=noise, device=device, **options)
    if isinstance(sampler, type) and issubclass(sampler, Sampler):
        return sampler(d, noise, device=device, **options)
    if not isinstance(sampler, Sampler):
        raise TorchprefTypeError(
            f"sampler must be a Sampler, a Sampler class or a registry name, got {type(sampler).__name__}"
        )
    if sampler.dim != d:
        raise ValidationError(f"the sampler has dim={sampler.dim} but the pool's features have {d}")
    if prior is not None and prior != sampler.prior:
        raise UnsupportedError(
            f'prior="{prior}" given beside {sampler!r}; set it on the sampler instead, or leave prior out'
        )
    if sampler.device != device:
        raise UnsupportedError(f"the sampler runs on {sampler.device} but the learner on {device}")
    if (
        type(sampler.noise) is not type(noise)
        or sampler.noise.beta != noise.beta
        or sampler.noise.options() != noise.options()
    ):
        raise UnsupportedError(
            f"the sampler samples under {sampler.noise!r} but the run's likelihood is {noise!r}; "
            "one noise model serves the whole run: give the same one to both, or leave likelihood out"
        )
    return sampler


def generator(seed: int, stream: str) -> torch.Generator:
    """A CPU generator seeded for the named stream ``stream`` of a run seeded ``seed``."""
    return torch.Generator().manual_seed(derive_seed(seed, stream))


@dataclass
class Streams:
    """The named random streams of one learner, each seeded from the run's seed.

    Attributes:
        sampler: posterior draws. selector: batch selection (and the random first batch).
        scoring: two-stage scoring's sample subsets. synth: non-batch synthesis' starts.
    """

    sampler: torch.Generator
    selector: torch.Generator
    scoring: torch.Generator
    synth: torch.Generator

    NAMES = ("sampler", "selector", "scoring", "synth")  # also their names in saved files

    @classmethod
    def for_seed(cls, seed: int) -> Streams:
        """Every stream of a run seeded ``seed`` (the synthesis stream is derived as ``"synthesis"``)."""
        return cls(generator(seed, "sampler"), generator(seed, "selector"), generator(seed, "scoring"),
                   generator(seed, "synthesis"))  # fmt: skip

    def state_tensors(self) -> dict[str, Tensor]:
        """``rng.<name>`` -> the generator's state (uint8), for a saved file."""
        return {f"rng.{name}": getattr(self, name).get_state() for name in self.NAMES}

    def load_state_tensors(self, tensors: dict[str, Tensor]) -> None:
        """Set every stream from the ``rng.<name>`` tensors of :meth:`state_tensors`."""
        for name in self.NAMES:
            getattr(self, name).set_state(tensors[f"rng.{name}"].to(torch.uint8))
