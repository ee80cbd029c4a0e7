"""Acquisition objectives: score candidate queries against posterior weight samples.

Each objective is an ``nn.Module`` holding the samples ``W [M, d]`` as a buffer, so
``.to(device)`` moves it; ``forward(psi [N, d]) -> [N]`` (higher is better) works in chunks of
N so that large pools score in bounded memory. Values are means over the M samples (the
paper's code reports M times these).

Volume removal under Bradley-Terry reaches its maximum 0.5 at any query whose answer is
balanced, including ``psi = 0`` (A and B identical); pools therefore exclude near-identical
pairs. The paper's approximate-likelihood form has no such degeneracy (it is 0 at psi = 0).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_matrix, check_positive
from .registry import Registry

OBJECTIVES: Registry[type[Objective]] = Registry("objective")


class Objective(nn.Module):
    """Base class: ``samples`` is ``M x d``; subclasses implement ``_score(psi_chunk)``.

    Args:
        samples: ``M x d`` posterior weight samples (unit length).
        beta: the model's rationality.
        chunk: rows of psi scored at once (memory is ``chunk x 2M``); default about 128 000 / M
            per torch thread (up to 4), which keeps each chunk in cache.
    """

    def __init__(self, samples: Tensor, beta: float = 1.0, chunk: int | None = None):
        super().__init__()
        check_matrix(samples, "samples")
        check_positive(beta, "beta")
        if chunk is not None:
            check_positive(chunk, "chunk")
        self.register_buffer("samples", samples)
        self.beta, self.chunk = float(beta), chunk

    def with_samples(self, samples: Tensor) -> Objective:
        """The same objective over other samples (``M' x d``)."""
        return type(self)(samples, beta=self.beta, chunk=self.chunk, **self._options())

    def _options(self) -> dict:
        return {}

    @property
    def dim(self) -> int:
        return self.samples.shape[1]

    def forward(self, psi: Tensor) -> Tensor:
        """Objective value of each query.

        Args:
            psi: ``N x d`` feature differences (any float dtype; scored in the samples' dtype).

        Returns:
            ``N`` values in the samples' dtype, on the samples' device.
        """
        check_matrix(psi, "psi", cols=self.dim)
        psi = psi.to(self.samples)
        Wt = self._weights()
        with torch.no_grad() if not psi.requires_grad else torch.enable_grad():
            # ~128k products per chunk and thread keeps a chunk in cache
            chunk = self.chunk or max(32, 128_000 * min(torch.get_num_threads(), 4) // self.samples.shape[0])
            return torch.cat([self._score(part, Wt) for part in psi.split(chunk)])

    def _weights(self) -> Tensor:
        """The ``d x M`` matrix the chunks are multiplied by: beta folded in once, y = beta psi . w."""
        return (self.beta * self.samples).T.contiguous()

    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"M={self.samples.shape[0]}, d={self.dim}, beta={self.beta}"


@OBJECTIVES.register("volume_removal")
class VolumeRemoval(Objective):
    """Volume removal: ``min(E_w[1 - P(I=+1|w)], E_w[1 - P(I=-1|w)])``.

    With ``likelihood="paper"`` (``P = min(1, exp(y))``) this is
    ``min(mean_m 1 - exp(-relu(y_m)), mean_m 1 - exp(-relu(-y_m)))``, ``y = beta psi . w_m``;
    with ``"softmax"`` it is ``min(mean sigmoid(y), 1 - mean sigmoid(y))``.

    Args:
        samples: ``M x d`` posterior weight samples.
        likelihood: ``"paper"`` or ``"softmax"``.
        beta: the model's rationality.
        chunk: rows of psi scored at once.
    """

    def __init__(
        self, samples: Tensor, likelihood: str = "paper", beta: float = 1.0, chunk: int | None = None
    ):
        super().__init__(samples, beta=beta, chunk=chunk)
        if likelihood not in ("paper", "softmax"):
            raise ValueError(f"unknown likelihood '{likelihood}'; known: paper, softmax")
        self.likelihood = likelihood

    def _options(self) -> dict:
        return {"likelihood": self.likelihood}

    def _weights(self) -> Tensor:
        Wt = super()._weights()
        # paper form: one product with [W, -W] gives y and -y for both answers at once
        return Wt if self.likelihood == "softmax" else torch.cat([Wt, -Wt], 1)

    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        if self.likelihood == "softmax":
            p = torch.sigmoid(psi @ Wt).mean(-1)
            return torch.minimum(p, 1 - p)
        # exp(min(y, 0)) | exp(min(-y, 0)) are P(A | w) | P(B | w) under min(1, exp(.)); two
        # in-place passes (clamp, exp). The volume removed is 1 - the larger mean.
        M = Wt.shape[1] // 2
        y = psi @ Wt
        y = torch.exp(y.clamp(max=0)) if y.requires_grad else y.clamp_(max=0).exp_()
        kept = y.view(-1, 2, M).sum(-1)
        return 1 - kept.max(-1).values / M

    def extra_repr(self) -> str:
        return super().extra_repr() + f", likelihood={self.likelihood}"


@OBJECTIVES.register("information_gain")
class InformationGain(Objective):
    """Mutual information (nats) between the answer and w under Bradley-Terry
    (Biyik et al. 2019): ``H(mean_m p_m) - mean_m H(p_m)``, ``p_m = sigmoid(beta psi . w_m)``.

    Args:
        samples: ``M x d`` posterior weight samples.
        beta: the model's rationality.
        chunk: rows of psi scored at once.
    """

    def __init__(
        self, samples: Tensor, beta: float = 1.0, chunk: int | None = None, likelihood: str = "softmax"
    ):
        super().__init__(samples, beta=beta, chunk=chunk)

    def _score(self, psi: Tensor, Wt: Tensor) -> Tensor:
        y = psi @ Wt
        p_mean = torch.sigmoid(y).mean(-1)
        # H(sigmoid(y)) = softplus(y) - y * sigmoid(y), stable for large |y|
        cond = (F.softplus(y) - y * torch.sigmoid(y)).mean(-1)
        return _binary_entropy(p_mean) - cond


def _binary_entropy(p: Tensor) -> Tensor:
    p = p.clamp(1e-12, 1 - 1e-12)
    return -(p * p.log() + (1 - p) * (1 - p).log())


def make_objective(
    name: str, samples: Tensor, likelihood: str = "paper", beta: float = 1.0, **kw
) -> Objective:
    """An objective by registry name (``"volume_removal"`` or ``"information_gain"``)."""
    return OBJECTIVES.get(name)(samples, likelihood=likelihood, beta=beta, **kw)


def two_stage_scores(
    objective: Objective,
    psi: Tensor,
    keep: int,
    subset: int = 150,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Approximate scoring: score all N with a random subset of the samples, keep the best
    ``keep`` (a generous shortlist) and rescore those exactly.

    Args:
        objective: the exact objective (its samples are subsampled for stage one).
        psi: ``N x d`` candidates.
        keep: shortlist size (clamped to N).
        subset: samples used in stage one (clamped to M).
        generator: picks the subset (CPU generator).

    Returns:
        ``(values, index)``: ``values [N]`` exact on the shortlist and ``-inf`` elsewhere,
        and the shortlist ``index [keep]``.
    """
    M = objective.samples.shape[0]
    subset = min(int(subset), M)
    keep = min(int(keep), psi.shape[0])
    pick = torch.randperm(M, generator=generator)[:subset].to(objective.samples.device)
    coarse = objective.with_samples(objective.samples[pick])(psi)
    index = torch.topk(coarse, keep).indices
    values = torch.full_like(coarse, -math.inf)
    values[index] = objective(psi[index])
    return values, index
