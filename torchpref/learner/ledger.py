"""One learner's queries: handed out, awaiting their answers, answered.

Ids count up from 0 over a run. A pending query keeps its pool index (``-1`` for a synthesised
one), its ``psi [d]`` and its inputs ``[2, z]`` until :meth:`Ledger.take` records its answer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..checks import check_answer_values, check_ids
from ..errors import ValidationError
from ..likelihood import NoiseModel


class Ledger:
    """The queries of one learner over a pool of ``size`` queries with ``dim`` features.

    Attributes:
        psi: the answered queries' ``psi`` (``[d]`` float32 each), in answer order.
        answers: their answers (+1, -1, and 0 for a tie).
        asked: ``[size]`` bool, the pool queries ever handed out.
        pending: query id -> (pool index, ``psi [d]``, ``inputs [2, z]``), in hand-out order.
        next_id: the id the next query handed out gets.
    """

    def __init__(self, size: int, dim: int, device: torch.device):
        self.dim, self.device = dim, device
        self.psi: list[Tensor] = []
        self.answers: list[int] = []
        self.asked = torch.zeros(size, dtype=torch.bool, device=device)
        self.pending: dict[int, tuple[int, Tensor, Tensor]] = {}
        self.next_id = 0

    @property
    def num_answered(self) -> int:
        """``n``, the queries answered so far."""
        return len(self.answers)

    @property
    def num_pending(self) -> int:
        """Queries handed out and not yet answered."""
        return len(self.pending)

    @property
    def pending_ids(self) -> list[int]:
        """The ids of the queries awaiting answers, in the order they were handed out."""
        return list(self.pending)

    def data(self) -> tuple[Tensor, Tensor]:
        """Answered queries: ``psi [n, d]`` (float32) and ``answers [n]`` (int64)."""
        if not self.psi:
            return torch.zeros(0, self.dim, device=self.device), torch.zeros(
                0, dtype=torch.long, device=self.device
            )
        return torch.stack(self.psi), torch.tensor(self.answers, dtype=torch.long, device=self.device)

    def hand_out(self, idx: Tensor, psi: Tensor, inputs: Tensor) -> Tensor:
        """Ids ``[b]`` (int64) for queries at pool ``idx [b]``, ``psi [b, d]``, ``inputs [b, 2, z]``."""
        ids = torch.arange(self.next_id, self.next_id + idx.numel(), dtype=torch.long)
        self.next_id += idx.numel()
        for qid, i, p, x in zip(ids.tolist(), idx.tolist(), psi, inputs):
            self.pending[qid] = (i, p, x)
        self.asked[idx[idx >= 0]] = True
        return ids

    def take(self, ids: Tensor | Sequence[int], answers: Tensor | Sequence[int], noise: NoiseModel) -> None:
        """Record ``answers`` for the pending queries ``ids`` (any order, any part of a batch).

        Raises:
            TypeError: ids that are not integers, or answers that are booleans.
            ValueError: unknown or repeated ids, or answers ``noise`` has no form for.
        """
        ids = check_ids(ids, "ids")
        answers = check_answer_values(answers)
        noise.check_answers(answers, ids.numel())
        if ids.unique().numel() != ids.numel():
            raise ValidationError("tell got the same query id twice")
        unknown = [int(i) for i in ids if int(i) not in self.pending]
        if unknown:
            raise ValidationError(f"query ids {unknown[:5]} are not awaiting answers")
        for qid, a in zip(ids.tolist(), answers.tolist()):
            _, p, _ = self.pending.pop(qid)
            self.psi.append(p.to(self.device, torch.float32))
            self.answers.append(int(a))

    def excluded(self, allow_repeats: bool) -> Tensor:
        """``[size]`` bool: the pool queries not to hand out again (asked, or only pending)."""
        return self.asked if not allow_repeats else self.pending_mask()

    def pending_mask(self) -> Tensor:
        """``[size]`` bool: the pool queries awaiting answers."""
        mask = torch.zeros_like(self.asked)
        idx = [i for i, _, _ in self.pending.values() if i >= 0]
        if idx:
            mask[torch.tensor(idx, device=self.device)] = True
        return mask

    def state_tensors(self, z: int) -> dict[str, Tensor]:
        """The ledger as named tensors (``answered.*``, ``asked``, ``pending.*``; ``z`` inputs per side)."""
        psi, answers = self.data()
        pending = list(self.pending.items())
        d = self.dim
        return {
            "answered.psi": psi,
            "answered.answers": answers,
            "asked": self.asked,
            "pending.ids": torch.tensor([q for q, _ in pending], dtype=torch.long),
            "pending.indices": torch.tensor([v[0] for _, v in pending], dtype=torch.long),
            "pending.psi": torch.stack([v[1] for _, v in pending]) if pending else torch.zeros(0, d),
            "pending.inputs": torch.stack([v[2] for _, v in pending]) if pending else torch.zeros(0, 2, z),
        }

    def load_state_tensors(self, state: dict[str, Tensor], next_id: int) -> None:
        """Take the tensors of :meth:`state_tensors` (checked by the caller) and the next id."""
        psi, answers = state["answered.psi"], state["answered.answers"]
        dev = self.device
        self.psi = [row.to(dev, torch.float32) for row in psi]
        self.answers = [int(a) for a in answers.tolist()]
        self.asked = state["asked"].to(dev, torch.bool).clone()
        self.pending = {
            int(q): (int(i), p.to(dev), x.to(dev))
            for q, i, p, x in zip(
                state["pending.ids"].tolist(),
                state["pending.indices"].tolist(),
                state["pending.psi"],
                state["pending.inputs"],
            )
        }
        self.next_id = int(next_id)
