"""How exactly can a learned feature map reproduce Driver's reward? Offline fits, no active loop.

Three fits on random Driver trajectories, scored by accuracy on held-out random pairs (the
metric of ``experiments/neural_features.py``):

- ``preferences``: one ensemble member (per-step MLP, the learner's training code) fitted to
  ``--answers`` noise-free answers to random pairs;
- ``task_features``: the same training code with the task's own features in place of the
  network (a linear reward over the true features);
- ``regression``: the same MLP regressed straight onto the true reward of ``2 x --answers``
  trajectories (mean squared error); its R^2 says how much of the reward it captures.

    python experiments/neural_features_fit.py                  # about 3 minutes here
    python experiments/neural_features_fit.py --answers 300 --quick
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--answers", type=int, default=1000, help="answered random pairs to fit")
    parser.add_argument("--holdout", type=int, default=2000, help="held-out random pairs")
    parser.add_argument("--seed", type=int, default=100, help="the w_true seed")
    parser.add_argument("--quick", action="store_true", help="fewer epochs (seconds)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from torchpref import envs
    from torchpref.features.maps import MLPFeatures, Normaliser, TaskFeatures, step_mask
    from torchpref.features.training import Member, TrainConfig, train_member
    from torchpref.features.trajectories import TrajectorySource
    from torchpref.users import random_w_true

    task = envs.make("driver")
    w = random_w_true(4, args.seed)

    def pairs(n: int, seed: int):
        x = task.sample_inputs(2 * n, generator=torch.Generator().manual_seed(seed))
        source = TrajectorySource(x, torch.arange(2 * n).reshape(n, 2), task)
        states, _, lengths = source.take(torch.arange(2 * n))
        return source, states, lengths, task.features(x).float() @ w

    train, states, lengths, reward = pairs(args.answers, 1)
    _, held_states, held_lengths, held_reward = pairs(args.holdout, 99)
    truth = held_reward[0::2] - held_reward[1::2] >= 0
    answers = torch.where(reward[0::2] - reward[1::2] >= 0, 1, -1)
    normaliser = Normaliser.fit(states, step_mask(lengths, states.shape[1], states.shape[0], states.device))
    epochs = 100 if args.quick else 2000
    config = TrainConfig(epochs=epochs, patience=max(epochs // 10, 10), bootstrap=False, holdout=0.1)

    def accuracy(r: torch.Tensor) -> float:
        return float(((r[0::2] - r[1::2] >= 0) == truth).float().mean())

    out: dict = {"answers": args.answers, "holdout": args.holdout, "seed": args.seed, "epochs": epochs}
    for name, net in (
        ("preferences", MLPFeatures(8, 4, normaliser=normaliser)),
        ("task_features", TaskFeatures(task)),
    ):
        torch.manual_seed(0)
        member = Member(net)
        start = time.perf_counter()
        pairs_index = torch.arange(2 * args.answers).reshape(-1, 2)
        stats = train_member(member, train, pairs_index, answers, config, torch.Generator().manual_seed(0))
        with torch.no_grad():
            held = accuracy(member.reward(held_states, None, held_lengths).float())
        out[name] = {"holdout_accuracy": held, **stats, "seconds": time.perf_counter() - start}

    torch.manual_seed(0)
    net = MLPFeatures(8, 1, normaliser=normaliser)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    start = time.perf_counter()
    for _ in range(epochs):
        loss = ((net(states, None, lengths)[:, 0] - reward) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        held = net(held_states, None, held_lengths)[:, 0]
        r2 = 1 - float(((held - held_reward) ** 2).mean() / held_reward.var())
    out["regression"] = {"holdout_accuracy": accuracy(held), "r2": r2, "seconds": time.perf_counter() - start}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
