"""``multitask``: one encoder trained on every task so far at once, a full batch of each per step, its loss the
mean of their SRL losses ``mean_{j<=k} L_j``: every task so far weighs alike. The reference the continual
learners are measured against, not a continual learner: it keeps every training point."""

from __future__ import annotations

from vcrl.learners import Learner, register_learner


@register_learner
class Multitask(Learner):
    """One encoder on every task so far at once."""

    name = "multitask"
    summary = "every task so far at once, the reference"
    rehearses = True
    later_step = ", at the last: every task so far"

    def rehearsal_sizes(self, k: int) -> list[int]:
        from vcrl.models.srl import BATCH_SIZE

        return [BATCH_SIZE] * k

    def rehearsed_loss(self, loss, earlier):
        return (loss + earlier.sum()) / (len(earlier) + 1)

    def stored_points(self, positions: list) -> int:
        return sum(d.points for d in {id(d): d for d in positions}.values())  # a task met again: its one dataset

    def step_cost(self, plain_s: float, csrl_s: float, num_tasks: int) -> float:
        return plain_s * (num_tasks + 1) / 2  # a batch of every task so far
