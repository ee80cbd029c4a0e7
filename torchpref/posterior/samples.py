"""What a sampler returns: its draws and where its chains ended.

:class:`Samples` holds the draws, their diagnostics and, where it is inferred, beta;
:class:`ChainState` where the chains ended, the warm start of the next call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..errors import TorchprefTypeError, ValidationError


@dataclass(frozen=True, eq=False)
class ChainState:
    """Where a sampler's chains ended, and the data they were drawn for: a warm start.

    Plain tensors only, so a state saves without pickle (:meth:`to_tensors`, e.g. with
    ``safetensors.torch.save_file``) and loads back (:meth:`from_tensors`).

    Attributes:
        samples: ``[M, d]`` raw chain samples, not normalised: inside the unit ball for the
            ``"ball"`` prior, the unconstrained ``z`` (any nonzero length) for ``"sphere"``;
            ``[M, d + 1]`` for ``"scaled"``: ``z`` and ``log beta`` in the last column. A
            state belongs to samplers of the prior it was drawn under.
        psi: ``[n, d]`` feature differences of the answered queries they were drawn for.
        answers: ``[n]`` the answers they were drawn for, in the sampler's float dtype
            (``+1``, ``-1``, and ``0`` for ties under a noise model with them).

    >>> state = ChainState(torch.zeros(4, 2), torch.ones(1, 2), torch.ones(1))
    >>> sorted(state.to_tensors())
    ['answers', 'psi', 'samples']
    >>> ChainState.from_tensors(state.to_tensors()).samples.shape
    torch.Size([4, 2])
    """

    samples: Tensor
    psi: Tensor
    answers: Tensor

    KEYS = ("samples", "psi", "answers")

    def to_tensors(self) -> dict[str, Tensor]:
        """``{"samples", "psi", "answers"}`` as contiguous copies (on the state's device)."""
        return {key: getattr(self, key).detach().contiguous().clone() for key in self.KEYS}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> ChainState:
        """The state saved by :meth:`to_tensors`.

        Extra keys are an error, so a mixed-up file is noticed; shapes are checked when a
        sampler takes the state as ``init``.
        """
        if not isinstance(tensors, dict):
            raise TorchprefTypeError(
                f"ChainState.from_tensors needs a dict of tensors, got {type(tensors).__name__}"
            )
        missing = [k for k in cls.KEYS if k not in tensors]
        extra = sorted(set(tensors) - set(cls.KEYS))
        if missing or extra:
            raise ValidationError(
                f"a chain state needs exactly the tensors {', '.join(cls.KEYS)}; "
                f"missing: {', '.join(missing) or 'none'}, unexpected: {', '.join(map(str, extra)) or 'none'}"
            )
        for key in cls.KEYS:
            if not isinstance(tensors[key], Tensor):
                raise TorchprefTypeError(
                    f"chain state '{key}' must be a torch.Tensor, got {type(tensors[key]).__name__}"
                )
        return cls(*(tensors[key] for key in cls.KEYS))

    def extends_to(self, psi: Tensor, answers: Tensor) -> bool:
        """Whether ``psi [n', d]`` and ``answers [n']`` start with this state's data.

        That is, the same first ``n`` rows, exactly: whether the state may warm-start a draw
        for them.
        """
        n = self.psi.shape[0]
        return n <= psi.shape[0] and torch.equal(psi[:n], self.psi) and torch.equal(answers[:n], self.answers)


@dataclass(frozen=True)
class Samples:
    """Posterior samples and how they were drawn.

    Attributes:
        samples: ``[M, d]`` weight samples, unit-length rows, in the sampler's dtype and on its
            device.
        diagnostics: floats; every sampler reports ``acceptance_rate``, ``ess`` (minimum over
            the d coordinates of the normalised samples), ``num_chains`` and ``steps`` (steps
            per chain, warm-up included); samplers with several chains add ``r_hat`` (maximum
            over the coordinates).
        state: the chains' :class:`ChainState` (raw samples and the data); pass it as the next
            call's ``init=`` to warm-start. Every sampler fills it; ``None`` only for
            :class:`Samples` built by hand.
        beta: ``[M]`` each sample's rationality where it is inferred (``prior="scaled"``),
            else ``None`` (the noise model's fixed ``beta``).

    >>> out = Samples(torch.tensor([[0.6, 0.8]]), beta=torch.tensor([10.0]))
    >>> out.scaled
    tensor([[6., 8.]])
    """

    samples: Tensor
    diagnostics: dict[str, float] = field(default_factory=dict)
    state: ChainState | None = None
    beta: Tensor | None = None

    @property
    def scaled(self) -> Tensor:
        """``[M, d]`` ``v = beta * w`` per sample (the samples themselves where beta is fixed).

        What an objective scores with ``beta = 1`` when the rationality is inferred.
        """
        return self.samples if self.beta is None else self.samples * self.beta[:, None].to(self.samples)


def beta_summary(beta: Tensor) -> tuple[float, list[float]]:
    """The mean and the central 90% interval ``[5%, 95%]`` of rationality samples ``beta [M]``.

    >>> beta_summary(torch.arange(1.0, 101.0))
    (50.5, [5.95, 95.05])
    """
    beta = beta.detach().double().cpu()
    return float(beta.mean()), beta.quantile(beta.new_tensor([0.05, 0.95])).tolist()


def normalise(W: Tensor) -> Tensor:
    """Rows of ``W [..., d]`` scaled to unit length."""
    return W / W.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(W.dtype).tiny)


def stack_samples(samples: Sequence[Samples]) -> Tensor:
    """The ``[P, M, d]`` stack of ``P`` participants' samples (e.g. from :meth:`Sampler.sample_many`).

    Raises:
        ValidationError: no samples, or samples of different shapes.

    >>> stack_samples([Samples(torch.ones(3, 2)), Samples(torch.zeros(3, 2))]).shape
    torch.Size([2, 3, 2])
    """
    shapes = {tuple(s.samples.shape) for s in samples}
    if len(shapes) != 1:
        raise ValidationError(
            "stack_samples needs at least one Samples, all of one shape [M, d]; got shapes "
            f"{sorted(shapes) or 'none'}"
        )
    return torch.stack([s.samples for s in samples])
