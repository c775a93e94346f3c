"""``replay``: experience replay of a coreset per task (Chaudhry et al. 2019, "On tiny episodic memories in
continual learning") over one encoder.

After each task ``points`` of its training points are kept (drawn uniformly a same-action group at a time, so that
every stored point keeps its partners: ``vcrl.encode.TaskData.coreset``); every later batch of the current task
comes with as many stored anchors, split evenly over the earlier positions, each scored by its own position's SRL
loss, and the batch's loss is ``(L_k + mean_j L_j) / 2``: the current batch and the stored ones weigh alike
(experience replay's batch of two equal halves). A task with fewer training points than ``points`` is kept whole.
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.learners import Learner, option, register_learner


@register_learner
class Replay(Learner):
    """One encoder; every batch comes with stored points of the earlier tasks."""

    name = "replay"
    summary = "a coreset of each earlier task in every batch"
    rehearses = True
    later_step = ", with the stored points"

    @dataclass(frozen=True)
    class Options:
        points: int = option(
            2000,
            "training points kept of each earlier task.",
            "Chaudhry et al. 2019 keep a few per class; here 1 % of the study's 200,000 training points a task, "
            "about 8 batches of 256 with their same-action partners",
            minimum=1,
            recorded_as="replay_points",
        )

    def rehearsal_sizes(self, k: int) -> list[int]:
        import numpy as np

        from vcrl.models.srl import BATCH_SIZE

        return [len(part) for part in np.array_split(np.arange(BATCH_SIZE), k)] if k else []

    def rehearsal_data(self, data, j: int, seed: int):
        import numpy as np

        if self.options.points >= data.points:
            return data
        return data.coreset(self.options.points, np.random.default_rng([seed, j]))  # the same on a resumed task

    def rehearsed_loss(self, loss, earlier):
        return (loss + earlier.mean()) / 2

    def stored_points(self, positions: list) -> int:
        return sum(min(self.options.points, d.points) for d in positions)

    def data_warning(self, earlier: dict[str, int]) -> str | None:
        smallest = min(earlier, key=earlier.get, default=None)
        if smallest is None or self.options.points <= earlier[smallest]:
            return None
        return (
            f"replay keeps {self.options.points} points of each earlier task, more than {smallest}'s "
            f"{earlier[smallest]} training points: it keeps all of a task that has fewer (--replay-points chooses "
            "fewer)"
        )

    def step_cost(self, plain_s: float, csrl_s: float, num_tasks: int) -> float:
        return plain_s * (2 * num_tasks - 1) / num_tasks  # two batches a step after the first task
