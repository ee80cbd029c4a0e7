"""The study report: what each participant's answers say about their reward, as figures and Markdown.

:func:`write_report` reads a study folder (nothing is written to it) and writes PNG figures and
``report.md`` (plus ``report.json`` with the table's numbers) to another folder:

- the posterior weight samples of each participant after their answers, one violin per
  participant and feature (the learner of their latest checkpoint, told any answer after it);
- the spread between participants: each one's posterior-mean direction ``w_hat`` per feature
  and the pairwise cosine similarities of the ``w_hat``;
- answer times (``answered_at - shown_at``, seconds);
- consistency on the planted repeats (the same pool query shown again, sides swapped): a
  repeat is consistent when the same trajectory is preferred both times (its stored outcome,
  in the pool's orientation, equals the original's; "about the same" only matches itself);
- with the true weights of simulated (or otherwise known) participants, the alignment
  ``cos(w_hat, w_true)``;
- each participant's optimal behaviour under ``w_hat`` (the best pool trajectory, or
  :func:`torchpref.behaviour.optimal_behaviour`), rendered by the task to a GIF and a still.

matplotlib (Agg) and Pillow are imported inside the functions that draw.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..errors import StudyError, TorchprefError, ValidationError
from ..posterior.samples import beta_summary
from .study import Study, feature_names, pool_task

BEHAVIOURS = ("pool", "optimize")
# Okabe & Ito (2008): distinguishable with every common colour-vision deficiency
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000")
DPI = 90
CLIP_SIDE = 320  # GIF frames are shrunk so that their longer side is at most this many pixels


@dataclass
class ParticipantResult:
    """One participant's numbers in the report.

    Attributes:
        id, name, number: the participant.
        answered: learning answers (planted repeats not counted).
        samples: ``[M, d]`` posterior samples (unit rows, float32, CPU).
        w_hat: ``[d]`` the normalised posterior mean.
        times: answer times in seconds (queries with a recorded ``shown_at``).
        repeats: answered planted repeats whose original is answered too.
        consistent: how many of them prefer the same trajectory both times.
        alignment: ``cos(w_hat, w_true)``, or None without truth.
        w_true: ``[d]`` the unit true weights, or None.
        behaviour: what the behaviour step produced (reward, files, or a note).
        beta: ``[M]`` posterior samples of the participant's rationality (how carefully they
            answer), where the study infers it; else None.
    """

    id: str
    name: str | None
    number: int
    answered: int
    samples: Tensor
    w_hat: Tensor
    times: list[float]
    repeats: int = 0
    consistent: int = 0
    alignment: float | None = None
    w_true: Tensor | None = None
    behaviour: dict[str, Any] = field(default_factory=dict)
    beta: Tensor | None = None

    @property
    def beta_mean(self) -> float | None:
        """The posterior mean of the rationality (None where it is not inferred)."""
        return None if self.beta is None else beta_summary(self.beta)[0]

    @property
    def beta_interval(self) -> list[float] | None:
        """The central 90% posterior interval ``[5%, 95%]`` of the rationality, or None."""
        return None if self.beta is None else beta_summary(self.beta)[1]

    @property
    def label(self) -> str:
        """The name, else the id."""
        return self.name or self.id

    @property
    def slug(self) -> str:
        """A file-name-safe tag: ``p01``, ``p02``, ..."""
        return f"p{self.number:02d}"

    @property
    def consistency(self) -> float | None:
        """The consistent fraction of the repeats (None without repeats)."""
        return self.consistent / self.repeats if self.repeats else None


# ---- numbers -------------------------------------------------------------------------------
def consistency_counts(queries) -> tuple[int, int]:
    """``(repeats, consistent)`` over one participant's queries (``Store.queries(pid)``).

    A planted repeat counts when it and its original are both answered; it is consistent when
    both outcomes (pool orientation: +1 A, -1 B, 0 the same) are equal.
    """
    by_id = {q.id: q for q in queries}
    pairs = [
        (q.outcome, by_id[q.repeat_of].outcome)
        for q in queries
        if q.repeat_of is not None and q.outcome is not None and q.repeat_of in by_id
        and by_id[q.repeat_of].outcome is not None
    ]  # fmt: skip
    return len(pairs), sum(a == b for a, b in pairs)


def answer_times(queries) -> list[float]:
    """Seconds from ``shown_at`` to ``answered_at`` of the answered queries that were marked shown."""
    return [
        q.answered_at - q.shown_at for q in queries if q.answered_at is not None and q.shown_at is not None
    ]


def resolve_truth(study: Study, truth: dict[str, Any] | None) -> dict[str, Tensor]:
    """``participant id -> [d]`` unit true weights from a mapping keyed by participant id or name.

    Raises:
        ValidationError: a key that is no participant's id or name (the known ones are named),
            or weights that are not ``d`` finite numbers, not all zero.
    """
    if not truth:
        return {}
    if not isinstance(truth, dict):
        raise ValidationError(
            f"truth must map participant ids or names to weight lists, got {type(truth).__name__}"
        )
    participants = study.store.participants()
    lookup = {p.id: p.id for p in participants}
    lookup.update({p.name: p.id for p in participants if p.name and p.name not in lookup})
    d = study.pool.dim
    out: dict[str, Tensor] = {}
    for key, w in truth.items():
        if key not in lookup:
            known = ", ".join(sorted(k for k in lookup)) or "none"
            raise ValidationError(
                f"truth names participant {key!r}, who is not in the study; known ids and names: {known}"
            )
        if not isinstance(w, (list, tuple)) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in w
        ):
            raise ValidationError(f"truth for {key!r} must be a list of {d} numbers")
        if len(w) != d:
            raise ValidationError(
                f"truth for {key!r} has {len(w)} weights but the pool's features have d = {d}"
            )
        t = torch.tensor([float(x) for x in w], dtype=torch.float64)
        if not bool(torch.isfinite(t).all()) or float(t.norm()) == 0.0:
            raise ValidationError(f"truth for {key!r} must be finite and not all zero")
        out[lookup[key]] = (t / t.norm()).float()
    return out


def participant_results(study: Study, truth: dict[str, Any] | None = None) -> list[ParticipantResult]:
    """Every participant with at least one answer, with their posterior after all their answers.

    Raises:
        StudyError: no participant has answered yet.
    """
    w_true = resolve_truth(study, truth)
    out = []
    for p in study.store.participants():
        queries = study.store.queries(p.id)
        learning = [q for q in queries if q.repeat_of is None and q.answer is not None]
        if not learning:
            continue
        # the latest checkpoint, or (damaged or missing) the learner replayed from the answer log
        learner, _ = study.learner_for(p, [q for q in queries if q.repeat_of is None])
        untold = [q for q in learning[learner.num_answered :] if q.learner_id in set(learner.pending_ids)]
        if untold:  # answers after the latest checkpoint (a study in progress)
            learner.tell([q.learner_id for q in untold], [q.outcome for q in untold])
        posterior = learner.posterior()
        samples = posterior.samples.detach().float().cpu()
        mean = samples.mean(0)
        w_hat = mean / mean.norm().clamp_min(1e-12)
        repeats, consistent = consistency_counts(queries)
        result = ParticipantResult(
            p.id, p.name, p.number, learner.num_answered, samples, w_hat, answer_times(queries),
            repeats, consistent,
        )  # fmt: skip
        if posterior.beta is not None:
            result.beta = posterior.beta.detach().float().cpu()
        if p.id in w_true:
            result.w_true = w_true[p.id]
            result.alignment = float(w_hat @ result.w_true)
        out.append(result)
    if not out:
        raise StudyError(
            f"no participant of the study in {study.directory} has answered yet; nothing to report"
        )
    return out


def cosine_matrix(w_hats: Tensor) -> Tensor:
    """``[P, P]`` cosine similarities of ``[P, d]`` directions."""
    unit = w_hats / w_hats.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return unit @ unit.T


# ---- figures -------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    _plt().close(fig)
    return path


def _weights_figure(results: list[ParticipantResult], names: list[str], path: Path) -> Path:
    plt = _plt()
    d, P = len(names), len(results)
    fig, axes = plt.subplots(d, 1, figsize=(max(5.0, 0.6 * P + 2), 2.0 * d), sharex=True, squeeze=False)
    x = list(range(1, P + 1))
    for j, (ax, name) in enumerate(zip(axes[:, 0], names)):
        colour = PALETTE[j % len(PALETTE)]
        parts = ax.violinplot([r.samples[:, j].numpy() for r in results], positions=x, showextrema=False)
        for body in parts["bodies"]:
            body.set_facecolor(colour)
            body.set_edgecolor("black")
            body.set_alpha(0.6)
        ax.scatter(x, [float(r.w_hat[j]) for r in results], color="white", edgecolor="black", zorder=3,
                   s=18, label="w_hat (posterior mean, normalised)")  # fmt: skip
        known = [(i, float(r.w_true[j])) for i, r in zip(x, results) if r.w_true is not None]
        if known:
            ax.scatter(*zip(*known), marker="D", color="black", s=20, zorder=4, label="w_true")
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_ylim(-1.05, 1.05)
        ax.set_ylabel(f"{name}\n(unit-norm weight)", fontsize=8)
    axes[0, 0].set_title("Posterior weight samples per participant (violins: samples)")
    axes[0, 0].legend(loc="lower center", bbox_to_anchor=(0.5, 1.12), fontsize=7, ncol=2)
    axes[-1, 0].set_xticks(x, [r.label for r in results], rotation=45, ha="right", fontsize=8)
    axes[-1, 0].set_xlabel("participant")
    return _save(fig, path)


def _spread_figure(results: list[ParticipantResult], names: list[str], path: Path) -> Path:
    plt = _plt()
    w = torch.stack([r.w_hat for r in results])  # P x d
    d, P = w.shape[1], w.shape[0]
    fig, ax = plt.subplots(figsize=(max(4.5, 1.3 * d), 3.4))
    ax.boxplot([w[:, j].numpy() for j in range(d)], positions=range(d), widths=0.5, showfliers=False)
    jitter = torch.linspace(-0.15, 0.15, P) if P > 1 else torch.zeros(1)
    for j in range(d):
        ax.scatter(j + jitter, w[:, j], color=PALETTE[j % len(PALETTE)], edgecolor="black", zorder=3, s=22,
                   label="w_hat of a participant" if j == 0 else None)  # fmt: skip
    first = next((i for i, r in enumerate(results) if r.w_true is not None), None)
    for i, r in enumerate(results):  # each w_true beside its participant's w_hat, joined by a line
        if r.w_true is None:
            continue
        xs = [j + float(jitter[i]) for j in range(d)]
        ax.scatter(
            xs, r.w_true, marker="x", color="black", s=18, zorder=4, label="w_true" if i == first else None
        )
        for x, a, b in zip(xs, r.w_hat.tolist(), r.w_true.tolist()):
            ax.plot([x, x], [a, b], color="grey", lw=0.6, zorder=2)
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_xticks(range(d), names, rotation=20, ha="right", fontsize=8)
    ax.set_xlabel("feature")
    ax.set_ylabel("w_hat component (unit-norm weight)")
    ax.set_ylim(-1.05, 1.05)
    ax.set_title("Spread of learned directions between participants")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def _cosine_figure(results: list[ParticipantResult], path: Path) -> Path:
    plt = _plt()
    c = cosine_matrix(torch.stack([r.w_hat for r in results])).numpy()
    P = len(results)
    size = (max(4.5, 0.45 * P + 2.5), max(3.5, 0.45 * P + 2))
    fig, ax = plt.subplots(figsize=size, layout="constrained")  # the title spans axes and colour bar
    image = ax.imshow(c, cmap="cividis", vmin=-1, vmax=1)
    labels = [r.label for r in results]
    ax.set_xticks(range(P), labels, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(P), labels, fontsize=7)
    if P <= 12:
        for i in range(P):
            for k in range(P):
                ax.text(k, i, f"{c[i, k]:.2f}", ha="center", va="center", fontsize=6,
                        color="black" if c[i, k] > 0.2 else "white")  # fmt: skip
    fig.colorbar(image, ax=ax, label="cosine similarity of w_hat (unitless)")
    fig.suptitle("Pairwise cosine similarity between participants", fontsize=10)
    return _save(fig, path)


def _times_figure(results: list[ParticipantResult], path: Path) -> Path:
    plt = _plt()
    with_times = [r for r in results if r.times]
    fig, ax = plt.subplots(figsize=(max(4.5, 0.5 * len(with_times) + 2), 3.2))
    ax.boxplot([r.times for r in with_times], widths=0.5)
    values = [t for r in with_times for t in r.times]
    if min(values) > 0 and max(values) / min(values) > 100:
        ax.set_yscale("log")
    ax.set_xticks(
        range(1, len(with_times) + 1), [r.label for r in with_times], rotation=45, ha="right", fontsize=8
    )
    ax.set_xlabel("participant")
    ax.set_ylabel("answer time (s, shown to answered)")
    ax.set_title("Answer times")
    ax.plot([], [], color="orange", label="median")
    ax.legend(fontsize=7)
    return _save(fig, path)


def _carefulness_figure(results: list[ParticipantResult], path: Path) -> Path:
    """Each participant's inferred rationality: posterior mean with its 90% interval (log scale)."""
    plt = _plt()
    shown = [r for r in results if r.beta is not None]
    fig, ax = plt.subplots(figsize=(max(4.5, 0.5 * len(shown) + 2), 3.2))
    means = [r.beta_mean for r in shown]
    low = [m - r.beta_interval[0] for m, r in zip(means, shown)]
    high = [r.beta_interval[1] - m for m, r in zip(means, shown)]
    ax.errorbar(range(len(shown)), means, yerr=[low, high], fmt="o", color=PALETTE[1], capsize=3,
                label="posterior mean, 90% interval")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xticks(range(len(shown)), [r.label for r in shown], rotation=45, ha="right", fontsize=8)
    ax.set_xlabel("participant")
    ax.set_ylabel("rationality β (higher: more careful)")
    ax.set_title("How carefully each participant answers")
    ax.legend(fontsize=7)
    return _save(fig, path)


def _carefulness_consistency_figure(
    results: list[ParticipantResult], path: Path
) -> tuple[Path, float | None]:
    """Inferred rationality against consistency on the planted repeats, and their rank correlation."""
    plt = _plt()
    shown = [r for r in results if r.beta is not None and r.repeats]
    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    x = [r.consistency for r in shown]
    y = [r.beta_mean for r in shown]
    err = [
        [m - r.beta_interval[0] for m, r in zip(y, shown)],
        [r.beta_interval[1] - m for m, r in zip(y, shown)],
    ]
    ax.errorbar(x, y, yerr=err, fmt="o", color=PALETTE[1], capsize=3, label="participant (90% interval)")
    for xi, yi, r in zip(x, y, shown):
        ax.annotate(r.label, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_yscale("log")
    ax.set_xlim(-0.05, 1.05)
    ax.set_xlabel("consistent repeats (fraction)")
    ax.set_ylabel("inferred rationality β")
    ax.set_title("Carefulness against consistency")
    ax.legend(fontsize=7)
    rho = None
    if len(shown) >= 3 and len(set(x)) > 1 and len(set(y)) > 1:
        from scipy.stats import spearmanr

        rho = float(spearmanr(x, y).statistic)
    return _save(fig, path), rho


def _bar_figure(labels, values, ylabel: str, title: str, path: Path, colour: str, ylim, note=None) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(4.5, 0.5 * len(labels) + 2), 3.2))
    ax.bar(range(len(labels)), values, color=colour, edgecolor="black", label=ylabel.split(" (")[0])
    if note is not None:
        for i, text in enumerate(note):
            ax.text(i, 0.02 if values[i] >= 0 else -0.08, text, ha="center", fontsize=7)
    ax.axhline(1.0, color="grey", ls="--", lw=0.8, label="perfect")
    ax.set_ylim(*ylim)
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=8)
    ax.set_xlabel("participant")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


# ---- behaviour -----------------------------------------------------------------------------
def _shrink(frames, side: int = CLIP_SIDE):
    """Frames resized (Pillow) so that their longer side is at most ``side`` pixels."""
    import numpy as np
    from PIL import Image

    h, w = frames.shape[1:3]
    scale = side / max(h, w)
    if scale >= 1:
        return frames
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.stack([np.asarray(Image.fromarray(f).resize(size, Image.BILINEAR)) for f in frames])


def _still(frames):
    """One image of a clip: its first, middle and last frames side by side."""
    import numpy as np

    picks = sorted({0, len(frames) // 2, len(frames) - 1})
    gap = np.full((frames.shape[1], 4, 3), 255, dtype=np.uint8)
    parts = []
    for i in picks:
        parts += [frames[i], gap]
    return np.concatenate(parts[:-1], axis=1)


def _behaviour_inputs(study: Study, task, results: list[ParticipantResult], behaviour: str):
    """``([P, z] inputs, [P] rewards under w_hat, method)`` of each participant's behaviour."""
    pool = study.pool
    w = torch.stack([r.w_hat for r in results])  # P x d
    if behaviour == "pool":
        if pool.trajectories is not None and pool.trajectories.inputs is not None:
            phi, inputs = pool.trajectories.features, pool.trajectories.inputs
        elif pool.inputs is not None:
            phi, inputs = pool.features.reshape(-1, pool.dim), pool.inputs.reshape(-1, pool.inputs.shape[-1])
        else:
            raise ValidationError("the pool holds features only, so it has no trajectory to show")
        scores = w.to(phi) @ phi.cpu().T  # P x N
        best = scores.argmax(dim=1)
        return inputs.cpu()[best], scores.gather(1, best[:, None])[:, 0], "best pool trajectory"
    from ..behaviour import optimal_behaviour

    found = [
        optimal_behaviour(task, r.w_hat.double(), pool=pool if pool.inputs is not None else None,
                          generator=torch.Generator().manual_seed(r.number), max_iter=50)
        for r in results
    ]  # fmt: skip
    inputs = torch.stack([f.inputs.float() for f in found])
    return inputs, torch.tensor([f.reward for f in found]), found[0].method


def _behaviours(study: Study, results: list[ParticipantResult], out: Path, behaviour: str, max_frames: int):
    """Render each participant's behaviour; returns a note (None when every clip was written)."""
    from ..envs.render import write_clip, write_image

    pool = study.pool
    if not pool.has_task:
        return "the pool has no task (it was made from features), so no behaviour can be shown"
    try:
        task = pool_task(study.config, pool)
        inputs, rewards, method = _behaviour_inputs(study, task, results, behaviour)
    except TorchprefError as err:
        return f"no behaviour shown: {str(err).splitlines()[0]}"
    for r, x, reward in zip(results, inputs, rewards.tolist()):
        r.behaviour = {"method": method, "reward": reward}
        try:
            frames = task.render(x, max_frames=max_frames)
        except (TorchprefError, ImportError) as err:
            return f"the task '{pool.task_name}' cannot render its trajectories ({str(err).splitlines()[0]})"
        frames = _shrink(frames)
        gif = write_clip(frames, out / f"behaviour_{r.slug}.gif", fps=study.config.fps)
        png = write_image(_still(frames), out / f"behaviour_{r.slug}.png")
        r.behaviour.update(gif=gif.name, png=png.name)
    return None


# ---- the page ------------------------------------------------------------------------------
def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _median(values: list[float]) -> float | None:
    return float(torch.tensor(values).median()) if values else None


def write_report(
    study: Study,
    out_dir: str | Path,
    truth: dict[str, list[float]] | None = None,
    *,
    behaviour: str = "pool",
    max_frames: int = 60,
) -> Path:
    """Write the study's report to ``out_dir``: PNG figures, behaviour clips and ``report.md``.

    Args:
        study: the open study (only read).
        out_dir: the folder to write (created).
        truth: optional ``participant id or name -> [d] w_true`` (any length, not all zero).
        behaviour: ``"pool"`` (the pool trajectory with the highest ``w_hat . phi``) or
            ``"optimize"`` (:func:`torchpref.behaviour.optimal_behaviour` from the nominal state).
        max_frames: at most this many frames per behaviour clip.

    Returns:
        The path of ``report.md`` (``report.json`` beside it holds the table's numbers).

    Raises:
        StudyError: no participant has answered yet.
        ValidationError: an unknown ``behaviour``, or truth for an unknown participant or of the
            wrong length.
    """
    if behaviour not in BEHAVIOURS:
        raise ValidationError(f"unknown behaviour {behaviour!r}; known: {', '.join(BEHAVIOURS)}")
    if not isinstance(max_frames, int) or max_frames < 1:
        raise ValidationError(f"max_frames must be a positive integer, got {max_frames!r}")
    results = participant_results(study, truth)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = feature_names(study.config, study.pool)
    labels = [r.label for r in results]
    figures: list[tuple[str, str]] = []  # (file, caption)

    truth_note = "; black diamonds: w_true" if any(r.w_true is not None for r in results) else ""
    _weights_figure(results, names, out / "weights.png")
    figures.append(
        (
            "weights.png",
            f"Posterior weight samples ({results[0].samples.shape[0]} per participant) after each "
            f"participant's answers, one panel per feature; white dots: w_hat{truth_note}.",
        )
    )
    _spread_figure(results, names, out / "spread.png")
    figures.append(
        ("spread.png", "Each participant's learned direction w_hat per feature (points), with its box.")
    )
    _cosine_figure(results, out / "cosine.png")
    figures.append(("cosine.png", "Cosine similarity between the participants' w_hat: 1 is the same reward."))
    if any(r.times for r in results):
        _times_figure(results, out / "answer_times.png")
        figures.append(
            ("answer_times.png", "Seconds from a query being shown to its answer, per participant.")
        )
    if any(r.repeats for r in results):
        values = [r.consistency or 0.0 for r in results]
        counts = [f"{r.consistent}/{r.repeats}" for r in results]
        title = "Consistency on planted repeats"
        path = out / "consistency.png"
        _bar_figure(
            labels, values, "consistent repeats (fraction)", title, path, PALETTE[2], (0, 1.1), counts
        )
        figures.append(
            (
                "consistency.png",
                "Fraction of planted repeats (same query, sides swapped) whose preferred trajectory was "
                "the same both times; counts on the bars.",
            )
        )
    if any(r.beta is not None for r in results):
        _carefulness_figure(results, out / "carefulness.png")
        figures.append(
            (
                "carefulness.png",
                "Each participant's inferred rationality β (how carefully they answer: the answer model "
                "is P(A) = sigmoid(β w . psi)), posterior mean and 90% interval.",
            )
        )
        if any(r.repeats for r in results if r.beta is not None):
            _, rho = _carefulness_consistency_figure(results, out / "carefulness_consistency.png")
            agree = (
                "too few participants for a rank correlation" if rho is None else f"Spearman ρ = {rho:.2f}"
            )
            figures.append(
                (
                    "carefulness_consistency.png",
                    "Inferred rationality against consistency on the planted repeats: careful participants "
                    f"should also repeat their answers ({agree}).",
                )
            )
    if any(r.alignment is not None for r in results):
        aligned = [r for r in results if r.alignment is not None]
        values = [r.alignment for r in aligned]
        title = "Alignment with the true weights"
        path = out / "alignment.png"
        ylabel = "alignment cos(w_hat, w_true)"
        _bar_figure([r.label for r in aligned], values, ylabel, title, path, PALETTE[0], (-1.05, 1.1))
        figures.append(
            (
                "alignment.png",
                "Alignment of each participant's w_hat with their w_true (1: the same direction).",
            )
        )
    note = _behaviours(study, results, out, behaviour, max_frames)

    lines = [
        f"# Study report: {study.config.task}",
        "",
        f"Study `{study.directory}`: method `{study.config.method}`, N = {study.config.queries} queries "
        f"in batches of {study.config.batch_size}, {study.config.planted_repeats} planted repeats, "
        f"{len(results)} participants with answers.",
        "",
        "## Participants",
        "",
    ]
    has_truth = any(r.alignment is not None for r in results)
    inferred = any(r.beta is not None for r in results)
    head = ["participant", "id", "answers", "consistent repeats", "median answer time (s)", "w_hat"]
    head += ["rationality β (90% interval)"] if inferred else []
    head += ["alignment"] if has_truth else []
    head += ["behaviour reward"] if not note else []
    lines += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in results:
        row = [r.label, f"`{r.id}`", str(r.answered),
               f"{r.consistent}/{r.repeats}" if r.repeats else "-", _fmt(_median(r.times), 3),
               "[" + ", ".join(f"{x:.2f}" for x in r.w_hat.tolist()) + "]"]  # fmt: skip
        if inferred:
            row.append(
                "-"
                if r.beta is None
                else f"{r.beta_mean:.3g} ({r.beta_interval[0]:.3g} to {r.beta_interval[1]:.3g})"
            )
        row += [_fmt(r.alignment, 3)] if has_truth else []
        row += [_fmt(r.behaviour.get("reward"), 3)] if not note else []
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"Features: {', '.join(f'`{n}`' for n in names)}.", ""]
    lines += ["## Figures", ""]
    for file, caption in figures:
        lines += [f"![{caption}]({file})", "", f"*{caption}*", ""]
    lines += ["## Optimal behaviour under each participant's w_hat", ""]
    if note:
        lines += [note + ".", ""]
    else:
        how = (
            "the pool trajectory with the highest w_hat . phi"
            if behaviour == "pool"
            else ("optimised controls from the task's nominal state (torchpref.behaviour.optimal_behaviour)")
        )
        lines += [f"Each clip shows {how}; the still shows its first, middle and last frames.", ""]
        for r in results:
            b = r.behaviour
            lines += [f"### {r.label}", "", f"![behaviour of {r.label}]({b['png']})", "",
                      f"[clip (GIF)]({b['gif']}), reward w_hat . phi = {b['reward']:.3f}", ""]  # fmt: skip
    (out / "report.md").write_text("\n".join(lines))
    table = [
        {
            "participant": r.id,
            "name": r.name,
            "answered": r.answered,
            "repeats": r.repeats,
            "consistent": r.consistent,
            "consistency": r.consistency,
            "median_answer_seconds": _median(r.times),
            "w_hat": r.w_hat.tolist(),
            "w_true": None if r.w_true is None else r.w_true.tolist(),
            "alignment": r.alignment,
            "beta_mean": r.beta_mean,
            "beta_interval": r.beta_interval,
            "behaviour": r.behaviour,
        }  # fmt: skip
        for r in results
    ]
    cosine = cosine_matrix(torch.stack([r.w_hat for r in results])).tolist()
    doc = {"task": study.config.task, "features": names, "participants": table, "cosine": cosine}
    doc["behaviour_note"] = note
    (out / "report.json").write_text(json.dumps(doc, indent=1))
    return out / "report.md"


__all__ = ["ParticipantResult", "answer_times", "consistency_counts", "participant_results", "resolve_truth",
           "write_report"]  # fmt: skip
