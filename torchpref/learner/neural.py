"""Active preference learning with learned features: ``r(xi) = w . f_theta(xi)``.

:class:`NeuralActiveLearner` has :class:`~torchpref.ActiveLearner`'s ``ask`` / ``tell`` /
``run`` / ``record`` API. After each batch of answers it

1. trains each of E ensemble members (a feature map plus a reward head) on every answer
   (:func:`~torchpref.learner.ensemble.train_members`: different initialisations and fold
   orders, the number of steps chosen by K-fold and refitted on all, the head fitted exactly),
2. re-embeds the pool's trajectories with every member: member e's learned ``psi_e [K, d]`` is
   ``f_e(A) - f_e(B)`` scaled by ``|w_e| / beta``, where ``w_e`` is its fitted head, so a
   unit-length weight with the run's rationality reproduces the fitted reward ("beta fitted"),
3. draws M posterior samples per member in that member's space with the core sampler's
   ``sample_many`` (members play the role of participants),
4. scores the pool with the whole ensemble's information gain about the answer,
   ``H[E_e E_w p] - E_e E_w H[p]``: the mean of the members' own information gains (each over
   its own samples and ``psi_e``) plus how much the members disagree on ``P(A over B)``
   (``disagreement``; other objectives average the members' values),
5. runs the core selector unchanged on the members' concatenated ``psi [K, E d]`` (distances in
   it are sums of the members' distances) and the averaged values.

Batches hand out the pool's own ``psi`` (its task features, which a simulated user answers
with); the learned ``psi`` drive the choice only.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .. import selectors
from ..callbacks import Callback, check_callbacks
from ..checks import as_float32, as_unit, check_answer_values, check_batch, check_ids, check_integer
from ..errors import ValidationError
from ..features.maps import (
    FEATURE_NETS,
    Normaliser,
    TaskFeatures,
    step_mask,
)
from ..features.training import TrainConfig, embed_many
from ..features.training import pretrain as pretrain_net
from ..features.trajectories import RawTrajectories, TrajectorySource
from ..objectives import objective_factory, objective_name
from ..posterior import make_sampler
from ..spec import check_component_options, check_disagreement, default_feature_dim
from .ensemble import (  # noqa: F401
    HeldOut,
    binary_entropy,
    column_scales,
    ensemble_disagreement,
    ensemble_information_gain,
    reward_spread,
    seeded_member,
    spearman,
    train_members,
)
from .loop import run_batches
from .neural_state import NeuralSaving
from .options import default_batch_size, default_objective, derive_seed, resolve_noise, resolve_selector
from .records import Batch, BatchRecord

if TYPE_CHECKING:
    from ..envs import Task
    from ..pool import QueryPool
    from ..users import User


class NeuralActiveLearner(NeuralSaving):
    """Batch active preference learning in a learned feature space.

    ``ActiveLearner(pool, features=Learned(...))`` makes one. The options that are not about
    the features (``selector``, ``objective``, ``likelihood``, ``beta``, ``delta``,
    ``batch_size``, ``prefilter``, ``num_samples``, ``sampler``, ``prior``,
    ``allow_repeats``, ``sampler_options``, ``selector_options``, ``callbacks``, ``seed``,
    ``device``, ``workers``) mean what they mean for :class:`~torchpref.ActiveLearner`, and
    apply in every member's learned space.

    Args:
        pool: the candidate queries (its ``psi`` are what batches hand to users).
        task: the pool's task (re-simulates trajectories; default ``pool.make_task()``).
        residual: residual features: each member's map is ``[standardised task features,
            g(xi)]`` with ``feature_dim`` learned outputs ``g``
            (:class:`~torchpref.features.ResidualFeatures`).
        net: learned feature net, a :data:`~torchpref.features.FEATURE_NETS` name (``"mlp"``,
            ``"conv"``).
        feature_dim: ``d``, learned features per member (None: 4, or 1 with ``residual``, as
            :class:`~torchpref.features.Learned` and :class:`~torchpref.features.Residual` have it).
        ensemble: E, members.
        pretrain: self-supervised pre-training of each member on the pool's trajectories.
        net_options: options of the net (``hidden``, ``layers``, ...).
        train: :class:`~torchpref.features.training.TrainConfig`.
        trajectories: ``"auto"`` (the pool's stored table if any, else re-simulate),
            ``"stored"`` or ``"simulate"``.
        w_true: ``[d_task]`` true weights over the pool's features (for the Spearman figure).
        holdout: a :class:`HeldOut` set, for held-out accuracy and rank correlation.
        chunk: trajectories embedded at once.
        disagreement: add the members' disagreement to the information gain (the ensemble's
            own information gain); None: when the objective is information gain under the
            softmax model.
        bayesian_head: sample each member's head from its posterior (the core sampler);
            False: each member's fitted head alone (then only the disagreement term scores).

    >>> from torchpref import QueryPool, SimulatedUser, envs
    >>> task = envs.make("lds", dim=2)
    >>> pool = QueryPool.sample(task, 60, seed=0)
    >>> learner = NeuralActiveLearner(pool, task, ensemble=2, feature_dim=2, batch_size=5, num_samples=50)
    >>> records = learner.run(SimulatedUser(torch.tensor([1.0, 0.0]), seed=0), 10)
    >>> [r.queries for r in records], learner.psi.shape
    ([5, 10], torch.Size([60, 4]))
    """

    def __init__(
        self,
        pool: QueryPool,
        task: Task | None = None,
        *,
        net: str = "mlp",
        feature_dim: int | None = None,
        ensemble: int = 3,
        pretrain: bool = False,
        net_options: dict[str, Any] | None = None,
        train: TrainConfig | None = None,
        trajectories: str = "auto",
        selector="successive_elimination",
        objective=None,
        likelihood=None,
        beta: float | None = 1.0,
        delta: float | None = None,
        batch_size: int | None = None,
        prefilter: int | None = None,
        num_samples: int = 1000,
        sampler: str = "adaptive_metropolis",
        prior: str | None = None,
        allow_repeats: bool = False,
        w_true: Tensor | None = None,
        holdout: HeldOut | None = None,
        callbacks: Sequence[Callback] = (),
        seed: int = 0,
        device: str | torch.device = "cpu",
        workers: int | None = None,
        chunk: int = 8192,
        residual: bool = False,
        disagreement: bool | None = None,
        bayesian_head: bool = True,
        sampler_options: Mapping[str, Any] | None = None,
        selector_options: Mapping[str, Any] | None = None,
    ):
        self.device = torch.device(device)
        self.pool = pool.to(self.device)
        FEATURE_NETS.get(net)
        if feature_dim is None:
            feature_dim = default_feature_dim("residual" if residual else "learned")
        check_integer(feature_dim, "feature_dim")
        check_integer(ensemble, "ensemble")
        check_integer(num_samples, "num_samples")
        self.batch_size = default_batch_size(selector) if batch_size is None else batch_size
        check_batch(len(self.pool), self.batch_size)
        self.selector = resolve_selector(selector, prefilter, selector_options)
        if self.selector is None:
            raise ValidationError(
                "learned features choose from the pool; the nonbatch method is not supported"
            )
        objective = default_objective(likelihood) if objective is None else objective
        self._objective, objective_class = objective_factory(objective)
        self.objective_name = objective_name(objective_class, objective)
        # the members' head norms carry the person's scale, so beta stays fixed (None: 1)
        beta = 1.0 if beta is None else beta
        self.noise = resolve_noise(likelihood, beta, delta, sampler, objective, objective_class)
        self.likelihood, self.beta = self.noise.name, self.noise.beta
        check_disagreement(disagreement, self.objective_name, self.likelihood)  # the rule, in spec_rules
        if disagreement is None:
            disagreement = self.objective_name == "information_gain" and self.likelihood == "softmax"
        self.residual, self.disagreement, self.bayesian_head = (
            bool(residual),
            bool(disagreement),
            bool(bayesian_head),
        )
        self.source = TrajectorySource.from_pool(self.pool, task, trajectories, chunk)
        self.task = self.source.task
        task_dim = TaskFeatures(self.task).feature_dim if self.residual else 0
        self.member_dim = int(feature_dim) + task_dim
        options = {} if prior is None else {"prior": prior}
        if sampler_options is not None:
            sampler_options = dict(check_component_options("sampler", sampler, sampler_options))
        options.update(sampler_options or {})
        self.sampler = make_sampler(
            sampler, self.member_dim, likelihood=self.noise, device=self.device, **options
        )
        self.net_name, self.feature_dim, self.ensemble = net, int(feature_dim), int(ensemble)
        # what save() writes and load() rebuilds from (checked to be plain JSON when saving)
        self.saved_options = {
            "net": net, "feature_dim": int(feature_dim), "ensemble": int(ensemble), "pretrain": pretrain,
            "net_options": net_options or {}, "train": dataclasses.asdict(train or TrainConfig()),
            "trajectories": trajectories, "selector": selector, "objective": objective,
            "likelihood": likelihood, "beta": beta, "delta": delta, "batch_size": self.batch_size,
            "prefilter": prefilter, "num_samples": int(num_samples), "sampler": sampler, "prior": prior,
            "allow_repeats": allow_repeats, "seed": int(seed), "chunk": int(chunk),
            "residual": self.residual, "disagreement": self.disagreement, "bayesian_head": self.bayesian_head,
        }  # fmt: skip
        if sampler_options is not None:  # only when given: a file without them reads as before them
            self.saved_options["sampler_options"] = sampler_options
        if selector_options is not None:
            self.saved_options["selector_options"] = dict(selector_options)
        self.num_samples, self.allow_repeats, self.workers = int(num_samples), allow_repeats, workers
        self.train_config, self.chunk, self.seed = train or TrainConfig(), int(chunk), int(seed)
        self.callbacks = check_callbacks(callbacks)
        self.w_true = None if w_true is None else as_unit(as_float32(w_true, "w_true"), "w_true")
        self.holdout = holdout
        # fixed input statistics from (up to 4096 of) the pool's trajectories
        g = torch.Generator().manual_seed(derive_seed(seed, "features/normaliser"))
        rows = torch.randperm(len(self.source), generator=g)[:4096]
        states, actions, lengths = self.source.take(rows, self.device)
        x = states if actions is None else torch.cat([states, actions], -1)
        normaliser = Normaliser.fit(x, step_mask(lengths, x.shape[1], x.shape[0], x.device))
        self.in_dim = x.shape[-1]
        residual_parts = None
        if self.residual:
            task_map = TaskFeatures(self.task).to(self.device)
            phi = task_map(states, actions, lengths).float()
            residual_parts = (task_map, phi.mean(0), phi.std(0))
        self.members = [
            seeded_member(
                net,
                self.in_dim,
                feature_dim,
                normaliser,
                net_options or {},
                derive_seed(seed, f"features/init/{e}"),
                residual_parts,
            ).to(self.device)
            for e in range(ensemble)
        ]
        self.pretrain_loss = None
        if pretrain:
            losses = []
            for e, m in enumerate(self.members):
                pg = torch.Generator().manual_seed(derive_seed(seed, f"features/pretrain/{e}"))
                net_e = m.net.learned if self.residual else m.net
                losses.append(pretrain_net(net_e, self.source, pg, device=self.device))
            self.pretrain_loss = sum(losses) / len(losses)
        # what every refit starts from (every answer, from the initialisation) and its steps
        self.initial = [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in self.members]
        self.steps: list[int | None] = [None] * ensemble  # Adam steps chosen by K-fold
        self.steps_n = [0] * ensemble  # answers when they were chosen
        self.cv_stats: list[dict[str, float]] = [{} for _ in range(ensemble)]
        self.reward_std: Tensor | None = None  # [E] each member's reward spread over the pool
        self.col_scale = torch.ones(ensemble, self.member_dim, device=self.device)  # [E, d] (residual)
        self.learned_share: float | None = None
        self.train_streams = [
            torch.Generator().manual_seed(derive_seed(seed, f"features/train/{e}")) for e in range(ensemble)
        ]
        # each member's fixed held-out answers and bootstrap weights, grown as answers arrive
        self.roles: list[tuple[Tensor, Tensor] | None] = [None] * ensemble
        self.sampler_streams = [
            torch.Generator().manual_seed(derive_seed(seed, f"sampler/{e}")) for e in range(ensemble)
        ]
        self.selector_stream = torch.Generator().manual_seed(derive_seed(seed, "selector"))
        self._indices: list[int] = []
        self._answers: list[int] = []
        self._asked = torch.zeros(len(self.pool), dtype=torch.bool, device=self.device)
        self._pending: dict[int, int] = {}
        self._next_id = 0
        self._state_n = -1  # answers the learned psi and samples are for
        self.psi_members: Tensor | None = None  # [E, K, d] learned psi, scaled
        self.samples: Tensor | None = None  # [E, M, d]
        self.train_stats: list[dict[str, float]] = []
        self._timings: dict[str, float] = {}
        self._last: dict[str, Any] = {"indices": [], "objective": [], "select_seconds": 0.0}

    # ---- state -------------------------------------------------------------------------
    @property
    def prior(self) -> str:
        """The sampler's prior over the weights: ``"ball"`` or ``"sphere"``."""
        return self.sampler.prior

    @property
    def selector_name(self) -> str:
        """The selector's name."""
        return self.selector.name

    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""
        return len(self._answers)

    @property
    def num_pending(self) -> int:
        """Queries handed out by ``ask`` and not yet answered."""
        return len(self._pending)

    @property
    def pending_ids(self) -> list[int]:
        """The ids of the queries handed out by ``ask`` and not yet answered, in order."""
        return list(self._pending)

    @property
    def psi(self) -> Tensor:
        """``[K, E d]`` the members' learned psi side by side (what the selector sees)."""
        self.update()
        return self.psi_members.permute(1, 0, 2).reshape(len(self.pool), -1)

    def data(self) -> tuple[Tensor, Tensor]:
        """Answered queries: pool indices ``[n]`` and answers ``[n]`` (int64)."""
        return torch.tensor(self._indices, dtype=torch.long), torch.tensor(self._answers, dtype=torch.long)

    # ---- learning ----------------------------------------------------------------------
    def update(self) -> None:
        """Train the members on the answers so far, re-embed the pool and draw the posteriors."""
        if self._state_n == self.num_answered:
            return
        t0 = time.perf_counter()
        idx, answers = self.data()
        pairs = self.source.pairs[idx.to(self.source.pairs.device)].cpu()
        self.train_stats = []
        if self.num_answered:
            # the answered trajectories, simulated (or read) once for all members
            rows, inverse = torch.unique(pairs.reshape(-1), return_inverse=True)
            states, actions, lengths = self.source.take(rows, self.device)
            answered = TrajectorySource(
                None, pairs, raw=RawTrajectories.from_rollout(states, lengths, actions)
            )
            local = inverse.reshape(-1, 2)
            self.train_stats = train_members(
                self.members, answered, local, answers, self.train_config, self.device, self.workers,
                streams=self.train_streams, roles=self.roles, initial=self.initial, steps=self.steps,
                steps_n=self.steps_n, cv_stats=self.cv_stats,
            )  # fmt: skip
        t1 = time.perf_counter()
        all_pairs = self.source.pairs.to(self.device)
        f = embed_many(
            [m.net for m in self.members], self.source, self.device, self.chunk, self.workers
        )  # [E, N, d]
        diff = f[:, all_pairs[:, 0]] - f[:, all_pairs[:, 1]]  # [E, K, d]
        ratio = math.sqrt(self.train_config.head_decay / self.train_config.learned_decay)
        self.col_scale = column_scales(diff, self.feature_dim if self.residual else 0, ratio)
        scale = self._scales()
        self.psi_members = diff * (self.col_scale * scale[:, None])[:, None, :]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t2 = time.perf_counter()
        dev_idx = idx.to(self.device)
        if self.bayesian_head:
            data = [(p[dev_idx], answers.to(self.device)) for p in self.psi_members]
            drawn = self.sampler.sample_many(data, self.num_samples, generators=self.sampler_streams)
            self.samples = torch.stack([s.samples.to(self.device) for s in drawn])
            self.diagnostics = {
                k: float(sum(float(s.diagnostics[k]) for s in drawn) / len(drawn))
                for k in drawn[0].diagnostics
            }
        else:  # each member's fitted head, as a unit weight in its scaled space
            heads = torch.stack([m.weight for m in self.members]).to(self.device) / self.col_scale
            self.samples = (heads / heads.norm(dim=1, keepdim=True).clamp_min(1e-12))[:, None]
            self.diagnostics = {}
        self._reward_spread(f)
        t3 = time.perf_counter()
        self._timings = {"train_seconds": t1 - t0, "embed_seconds": t2 - t1, "sample_seconds": t3 - t2}
        self._state_n = self.num_answered

    def _scales(self) -> Tensor:
        """``[E]`` each member's psi scale: the length of its head in the sampler's coordinates over beta."""
        col = self.col_scale.to(self.device)
        heads = torch.stack([m.weight.to(self.device) for m in self.members]) / col
        return heads.norm(dim=1).clamp_min(1e-3) / self.beta

    def _head_means(self) -> Tensor:
        """``[E, d]`` each member's posterior-mean head in its net's own units."""
        scale = self._scales().to(self.samples.device)
        return self.samples.mean(1).float() * scale[:, None] * self.col_scale.to(self.samples.device)

    def _reward_spread(self, f: Tensor) -> None:
        """Each member's reward spread over the pool's ``f [E, N, d]`` (:func:`reward_spread`)."""
        learned = self.feature_dim if self.residual else 0
        self.reward_std, share = reward_spread(f, self._head_means().to(f), learned)
        if self.residual:
            self.learned_share = share

    def score(self) -> Tensor:
        """``[K]`` objective values: the members' own values averaged, or the ensemble's information gain.

        Under the softmax model, information gain is :func:`ensemble_information_gain` (with
        ``disagreement``: the members' disagreement added, the ensemble's own information gain);
        other objectives average the members' values, each with its own samples over its psi.
        """
        self.update()
        if self.objective_name == "information_gain" and self.likelihood == "softmax":
            return ensemble_information_gain(
                self.psi_members, self.samples, self.beta, self.disagreement, workers=self.workers
            )
        options = dict(
            likelihood=self.likelihood, beta=self.beta, workers=self.workers, **self.noise.options()
        )
        values = [self._objective(s, **options)(psi) for psi, s in zip(self.psi_members, self.samples)]
        return torch.stack(values).mean(0)

    def reward(self, source: TrajectorySource) -> Tensor:
        """``[N]`` learned reward of ``source``'s trajectories.

        Each member's posterior-mean reward, divided by its standard deviation over the pool's
        trajectories (a common scale), averaged over the members.
        """
        self.update()
        nets = [m.net for m in self.members]
        f = embed_many(nets, source, self.device, self.chunk, self.workers)  # [E, N, d]
        if self.reward_std is None:  # a learner loaded from a file that predates it
            self._reward_spread(embed_many(nets, self.source, self.device, self.chunk, self.workers))
        r = torch.einsum("end,ed->en", f, self._head_means().to(f))
        return (r / self.reward_std.to(r)[:, None]).mean(0)

    # ---- asking ------------------------------------------------------------------------
    def ask(self, b: int | None = None) -> Batch:
        """The next ``b`` queries (the first batch at random, as in the paper)."""
        b = self.batch_size if b is None else check_integer(b, "b")
        start = time.perf_counter()
        excluded = self._asked.clone() if not self.allow_repeats else torch.zeros_like(self._asked)
        for i in self._pending.values():
            excluded[i] = True
        left = len(self.pool) - int(excluded.sum())
        if b > left:
            raise ValidationError(f"batch size b={b} is larger than the queries left in the pool ({left})")
        first = self.num_answered + len(self._pending) == 0
        if first or self.selector.fn is selectors.SELECTORS.get("random"):
            values = torch.zeros(len(self.pool), device=self.device).masked_fill_(excluded, -math.inf)
            idx = selectors.select("random", self.pool.psi, values, b, generator=self.selector_stream)
            chosen = torch.full((b,), math.nan, device=self.device)
        else:
            values = self.score().masked_fill(excluded, -math.inf)
            idx = self.selector(self.psi, values, b, generator=self.selector_stream)
            chosen = values[idx]
        ids = torch.arange(self._next_id, self._next_id + b, dtype=torch.long)
        self._next_id += b
        for qid, i in zip(ids.tolist(), idx.tolist()):
            self._pending[qid] = i
        self._asked[idx] = True
        inputs = self.pool.inputs[idx] if self.pool.inputs is not None else self.pool.psi.new_zeros(b, 2, 0)
        seconds = time.perf_counter() - start
        self._last = {
            "indices": idx.tolist(),
            "objective": chosen.tolist(),
            "select_seconds": 0.0 if first else seconds,
        }
        return Batch(ids, idx, inputs, self.pool.psi[idx], chosen)

    def tell(self, ids: Tensor | Sequence[int], answers: Tensor | Sequence[int]) -> None:
        """Record answers (+1: A preferred, -1: B) for pending query ids."""
        ids = check_ids(ids, "ids")
        answers = check_answer_values(answers)
        self.noise.check_answers(answers, ids.numel())
        unknown = [int(i) for i in ids if int(i) not in self._pending]
        if unknown or ids.unique().numel() != ids.numel():
            raise ValidationError(f"query ids {unknown[:5]} are not awaiting answers (or repeated)")
        for qid, a in zip(ids.tolist(), answers.tolist()):
            self._indices.append(self._pending.pop(qid))
            self._answers.append(int(a))

    # ---- reporting ---------------------------------------------------------------------
    def evaluate(self) -> dict[str, float]:
        """Held-out accuracy and Spearman rank correlation of the learned reward (needs ``holdout``)."""
        if self.holdout is None:
            return {}
        r = self.reward(self.holdout.source).cpu()
        guess = r[0::2] - r[1::2] >= 0
        out: dict[str, float] = {}
        if self.w_true is not None:
            truth = self.holdout.psi @ self.w_true >= 0
            out["holdout_accuracy"] = float((guess == truth).float().mean())
            out["spearman"] = spearman(r.double(), (self.holdout.phi @ self.w_true).double())
        return out

    def record(self, answers: Sequence[int] = ()) -> BatchRecord:
        """A record of the state after the latest answers (trains and samples if needed)."""
        self.update()
        stats = self.train_stats
        mean = lambda k: float(sum(s[k] for s in stats) / len(stats)) if stats else math.nan  # noqa: E731
        scalars = {"features/train_loss": mean("loss"), "features/val_accuracy": mean("val_accuracy")}
        if stats:
            scalars["features/steps"] = mean("epochs")
        if self.residual and self.learned_share is not None:
            scalars["features/learned_share"] = self.learned_share
        scores = self.evaluate()
        if "spearman" in scores:
            scalars["features/spearman"] = scores["spearman"]
        scalars.update({f"time/{k}": v for k, v in self._timings.items()})
        w_hat = self.samples[0].mean(0).float().cpu()
        return BatchRecord(
            queries=self.num_answered,
            alignment=None,
            w_hat=w_hat.tolist(),
            diagnostics=self.diagnostics,
            indices=self._last["indices"],
            answers=[int(a) for a in answers],
            objective=self._last["objective"],
            sample_seconds=self._timings.get("sample_seconds", 0.0),
            select_seconds=self._last["select_seconds"],
            holdout_accuracy=scores.get("holdout_accuracy"),
            extra={"scalars": scalars, "train": stats},
        )

    # ---- saving ------------------------------------------------------------------------
    def run(self, user: User, num_queries: int) -> list[BatchRecord]:
        """Ask ``num_queries`` queries in batches, answering each with ``user`` (as ``ActiveLearner.run``)."""
        return run_batches(self, user, num_queries)
