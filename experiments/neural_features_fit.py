"""What limits a learned Driver reward: the network's capacity or the number of answers? Offline fits.

Everything is scored by accuracy on held-out random pairs against the true reward (the metric
of ``experiments/neural_features.py``), with noisy answers from the same softmax user
(``beta`` 10) to random pairs, no active loop. Three parts:

- ``capacity``: the learner's per-step MLP regressed straight onto the true reward of 2 000
  trajectories by full-batch L-BFGS; its R^2 and pair accuracy say what the network can
  represent when data are no limit;
- ``answers``: an ensemble of 3 members trained by the learner's own code on N noisy answers,
  for growing N, next to the same code with the task's features in place of the network; also
  scored on the wider half of the held-out pairs (true reward gap at least the median);
- ``variants``: at ``--variants-at`` answers, the network's size, regularisation, fitting
  options and ensemble size, and a random-feature (kernel) logistic regression over the same
  per-step inputs.

The ``w_true`` seeds (100 on) are not those of the reported experiment (0 to 4).

    python experiments/neural_features_fit.py --out docs/results/neural_features/fit.json   # 13 min here
    python experiments/neural_features_fit.py --quick       # seconds
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

VARIANTS = {  # name -> (TrainConfig fields, MLPFeatures options, feature_dim, ensemble)
    "default": ({}, {}, 4, 3),
    "ensemble 6": ({}, {}, 4, 6),
    "hidden 16": ({}, {"hidden": 16}, 4, 3),
    "hidden 64": ({}, {"hidden": 64}, 4, 3),
    "1 layer": ({}, {"layers": 1}, 4, 3),
    "3 layers": ({}, {"layers": 3}, 4, 3),
    "feature_dim 2": ({}, {}, 2, 3),
    "feature_dim 8": ({}, {}, 8, 3),
    "weight_decay 1e-2": ({"weight_decay": 1e-2}, {}, 4, 3),
    "weight_decay 1e-4": ({"weight_decay": 1e-4}, {}, 4, 3),
    "lr 3e-3, 600 epochs": ({"lr": 3e-3, "epochs": 600, "patience": 60}, {}, 4, 3),
    "holdout 0.1": ({"holdout": 0.1}, {}, 4, 3),
    "no bootstrap": ({"bootstrap": False}, {}, 4, 3),
}


class Data:
    """Random Driver trajectories for fitting (``trajectories``) and held-out pairs."""

    def __init__(self, trajectories: int, holdout_pairs: int):
        from torchpref import envs
        from torchpref.features.maps import Normaliser
        from torchpref.features.trajectories import TrajectorySource

        self.task = task = envs.make("driver")

        def draw(n: int, seed: int):
            x = task.sample_inputs(n, generator=torch.Generator().manual_seed(seed))
            source = TrajectorySource(x, torch.arange(n).reshape(-1, 2), task)
            states, _, lengths = source.take(torch.arange(n))
            return source, states, lengths, task.features(x).float()

        self.source, self.states, self.lengths, self.phi = draw(trajectories, 1)
        _, self.held_states, self.held_lengths, self.held_phi = draw(2 * holdout_pairs, 99)
        self.normaliser = Normaliser.fit(self.states)

    def answers(self, n: int, w: torch.Tensor, seed: int, beta: float = 10.0):
        """``[n, 2]`` random pairs of the fitting trajectories and a softmax user's answers."""
        g = torch.Generator().manual_seed(seed)
        pairs = torch.randint(len(self.phi), (n, 2), generator=g)
        p = torch.sigmoid(beta * (self.phi[pairs[:, 0]] - self.phi[pairs[:, 1]]) @ w)
        return pairs, torch.where(torch.rand(n, generator=g) < p, 1, -1)

    def accuracy(self, reward: torch.Tensor, w: torch.Tensor, wide: bool = False) -> float:
        """Share of held-out pairs that ``reward [2 P]`` orders as the true reward does.

        ``wide``: only the half of the pairs whose true reward gap is at least the median gap.
        """
        gap = (self.held_phi[0::2] - self.held_phi[1::2]) @ w
        right = (reward[0::2] - reward[1::2] >= 0) == (gap >= 0)
        if wide:
            right = right[gap.abs() >= gap.abs().median()]
        return float(right.float().mean())


def ensemble_reward(
    data: Data, n: int, w, seed: int, variant: str, task_features: bool = False, train: dict | None = None
):
    """``[2 P]`` held-out rewards of an ensemble trained by the learner's code on ``n`` noisy answers.

    ``train``: TrainConfig fields over the variant's (``--quick``: fewer steps).
    """
    from torchpref.features.maps import MLPFeatures, TaskFeatures
    from torchpref.features.training import Member, TrainConfig, extend_roles, train_member

    fields, options, dim, ensemble = VARIANTS[variant]
    config = TrainConfig(**{**fields, **(train or {})})
    pairs, answers = data.answers(n, w, seed)
    total = torch.zeros(data.held_states.shape[0])
    for e in range(ensemble):
        torch.manual_seed(1000 * seed + e)
        net = (
            TaskFeatures(data.task)
            if task_features
            else MLPFeatures(8, dim, normaliser=data.normaliser, **options)
        )
        member, g = Member(net), torch.Generator().manual_seed(e)
        roles = extend_roles(None, n, config, g)
        train_member(member, data.source, pairs, answers, config, g, roles=roles)
        with torch.no_grad():
            r = member.reward(data.held_states, None, data.held_lengths).float()
        total += r / r.std().clamp_min(1e-12)  # members on one scale before averaging
    return total


def ensemble_accuracy(
    data: Data, n: int, w, seed: int, variant: str, task_features: bool = False, train: dict | None = None
) -> float:
    """Held-out accuracy of :func:`ensemble_reward`."""
    return data.accuracy(ensemble_reward(data, n, w, seed, variant, task_features, train), w)


def kernel_accuracy(
    data: Data, n: int, w, seed: int, bandwidth: float, penalty: float, width: int = 256
) -> float:
    """Logistic regression over the time-mean of random Fourier features of each step's input."""
    g = torch.Generator().manual_seed(0)
    freq = torch.randn(8, width, generator=g) / bandwidth
    phase = 2 * math.pi * torch.rand(width, generator=g)

    def features(states):
        return torch.cos(data.normaliser(states) @ freq + phase).mean(1)

    phi, held = features(data.states), features(data.held_states)
    mean, std = phi.mean(0), phi.std(0).clamp_min(1e-9)
    phi, held = (phi - mean) / std, (held - mean) / std
    pairs, answers = data.answers(n, w, seed)
    psi, y = phi[pairs[:, 0]] - phi[pairs[:, 1]], answers.float()
    v = torch.zeros(width, requires_grad=True)
    opt = torch.optim.LBFGS([v], max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.softplus(-y * (psi @ v)).mean() + penalty * (v**2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return data.accuracy(held @ v.detach(), w)


def capacity(data: Data, w, iterations: int, rows: int = 2000) -> dict:
    """The per-step MLP regressed onto the true reward of ``rows`` trajectories by full-batch L-BFGS."""
    from torchpref.features.maps import MLPFeatures

    torch.manual_seed(0)
    net = MLPFeatures(8, 1, normaliser=data.normaliser)
    states, lengths = data.states[:rows], data.lengths[:rows]
    target = data.phi[:rows] @ w
    opt = torch.optim.LBFGS(
        net.parameters(), max_iter=iterations, history_size=50, line_search_fn="strong_wolfe",
        tolerance_grad=1e-10, tolerance_change=1e-14,
    )  # fmt: skip

    def closure():
        opt.zero_grad()
        loss = ((net(states, None, lengths)[:, 0] - target) ** 2).mean()
        loss.backward()
        return loss

    start = time.perf_counter()
    opt.step(closure)
    with torch.no_grad():
        held = net(data.held_states, None, data.held_lengths)[:, 0]
    truth = data.held_phi @ w
    r2 = 1 - float(((held - truth) ** 2).mean() / truth.var())
    return {"trajectories": min(rows, len(target)), "r2": r2, "holdout_accuracy": data.accuracy(held, w),
            "seconds": time.perf_counter() - start}  # fmt: skip


def _mean(values: list[float]) -> dict:
    from torchpref.reproduce import mean_se

    m, se, _ = mean_se(values)
    return {"mean": m, "se": se, "seeds": values}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes (seconds), for the tests")
    parser.add_argument("--seeds", type=int, default=5, help="w_true seeds, from 100")
    parser.add_argument("--answers", type=int, nargs="+", default=[100, 300, 1000, 3000])
    parser.add_argument("--variants-at", type=int, default=300, help="answers for the variants")
    parser.add_argument("--out", default=None, help="write the results here as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from torchpref.users import random_w_true

    train = None  # the variants' own TrainConfig fields
    if args.quick:
        args.seeds, args.answers, args.variants_at = 1, [20, 40], 40
        train = {"epochs": 40}  # of 150: the quick run checks the pipeline, not the fits
    data = Data(200 if args.quick else 6000, 100 if args.quick else 2000)
    seeds = [100 + s for s in range(args.seeds)]
    ws = {s: random_w_true(4, s) for s in seeds}
    start = time.perf_counter()
    out: dict = {
        "seeds": seeds,
        "beta": 10.0,
        "trajectories": len(data.phi),
        "holdout_pairs": len(data.held_phi) // 2,
    }

    out["capacity"] = capacity(data, ws[seeds[0]], 20 if args.quick else 1000)
    print("capacity", json.dumps(out["capacity"]), flush=True)

    out["answers"] = {}
    for n in args.answers:
        row = {}
        for name, task_features in (("learned", False), ("task_features", True)):
            rewards = {s: ensemble_reward(data, n, ws[s], s, "default", task_features, train) for s in seeds}
            row[name] = _mean([data.accuracy(rewards[s], ws[s]) for s in seeds])
            row[f"{name}_wide_pairs"] = _mean([data.accuracy(rewards[s], ws[s], wide=True) for s in seeds])
        out["answers"][str(n)] = row
        print(n, "answers:", {k: round(v["mean"], 3) for k, v in row.items()}, flush=True)

    n = args.variants_at
    out["variants"] = {"answers": n}
    for name in VARIANTS if not args.quick else ["default", "no bootstrap"]:
        if name == "default" and str(n) in out["answers"]:  # the same fits as that answers row
            out["variants"][name] = out["answers"][str(n)]["learned"]
        else:
            out["variants"][name] = _mean(
                [ensemble_accuracy(data, n, ws[s], s, name, train=train) for s in seeds]
            )
        print(name, round(out["variants"][name]["mean"], 3), flush=True)
    for bandwidth, penalty in [(2.0, 0.1), (4.0, 0.1), (4.0, 1.0)]:
        name = f"kernel, bandwidth {bandwidth:g}, penalty {penalty:g}"
        out["variants"][name] = _mean([kernel_accuracy(data, n, ws[s], s, bandwidth, penalty) for s in seeds])
        print(name, round(out["variants"][name]["mean"], 3), flush=True)
    out["seconds"] = time.perf_counter() - start
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
