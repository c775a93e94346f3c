"""``packnet``: PackNet (Mallya & Lazebnik 2018), every weight matrix entry of the actor owned by one task.

After task k (not the last) the smallest ``(K-k-1)/(K-k)`` of task k's entries are set to 0 and handed to task k+1
(an equal share for every task left); task k retrains on the rest for the last ``retrain`` fraction of its steps,
then its entries are frozen. Biases (and a single log-std) are frozen after the first task; a per-position log-std
row learns only during its own task. Task j is scored with the entries owned by tasks ``<= j`` and the others at 0,
so its actions are bitwise those it had when it was frozen. Frozen entries get no gradient, and with Adam's state
cleared at every change their update is exactly zero.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

from vcrl.methods import Method, clear_optimizer_state, option, register_method
from vcrl.methods._actor import actor_parameters


@register_method
class PackNet(Method):
    """Prune, retrain, freeze: each task keeps the weight entries it was frozen with."""

    name = "packnet"
    summary = "prune, retrain, freeze"

    @dataclass(frozen=True)
    class Options:
        retrain: float = option(
            0.1,
            "the fraction of each task's steps spent retraining after its pruning.",
            "Continual World retrains 100k steps after each task of 1M; here they come out of the task's own, so "
            "that every method takes the same steps",
            above=0,
            below=1,
            recorded_as="packnet_retrain_fraction",
        )

    @classmethod
    def retrain_steps(cls, config) -> int:
        """The steps of a position after its pruning (a whole number of rollouts, at least one)."""
        rollouts = config.steps_per_task // config.rollout_steps
        return config.rollout_steps * max(1, round(rollouts * config.method_options.retrain))

    @classmethod
    def phases(cls, config) -> list[dict]:
        out = super().phases(config)
        for phase in out[:-1]:
            phase["prune_at"] = phase["end"] - cls.retrain_steps(config)
        return out

    @classmethod
    def check(cls, config) -> str | None:
        steps = cls.retrain_steps(config)
        if steps >= config.steps_per_task:
            return (
                f"packnet retrains {steps} steps after pruning, all of a task's {config.steps_per_task}: give each "
                "task more --steps"
            )
        return None

    def attach(self, policy) -> None:
        import torch

        super().attach(policy)
        if not hasattr(self, "owners"):
            self.owners = {  # the weight matrices (not a per-position log-std table: its row k is task k's)
                n: torch.zeros(p.shape, dtype=torch.int16)
                for n, p in actor_parameters(policy)
                if p.ndim == 2 and n != "log_std"
            }
            self.frozen_rest = False  # biases and log-stds, after the first task
            self.pruned_tasks = 0  # tasks 0 .. pruned_tasks - 1 were pruned
            self.pruned_log_stds = False

    def before_step(self) -> None:
        import torch

        for name, p in actor_parameters(self.policy):
            if p.grad is None:
                continue
            if name in self.owners:
                p.grad.mul_((self.owners[name] == self.task).to(p.grad.dtype))
            elif name == "log_std" and p.ndim == 2:  # a row per position: only the current task's learns
                p.grad[torch.arange(len(p)) != self.task] = 0.0
            elif self.frozen_rest:
                p.grad.zero_()

    def end_task(self, k: int, observations) -> None:
        """Freeze biases (a single log-std too); before the last task, prune task ``k``'s weight entries (then it
        retrains)."""
        import torch

        self.frozen_rest = True
        if k >= self.num_tasks - 1:
            return
        self.pruned_tasks = k + 1
        left = self.num_tasks - k - 1
        fraction = left / (left + 1)
        with torch.no_grad():
            for name, p in actor_parameters(self.policy):
                if name not in self.owners:
                    continue
                owner = self.owners[name]
                mine = owner == k
                values = p.detach().abs()[mine]
                if values.numel() == 0:
                    continue
                cut = values.sort().values[min(int(values.numel() * fraction), values.numel() - 1)]
                pruned = mine & (p.detach().abs() <= cut)
                p[pruned] = 0.0
                owner[pruned] = k + 1
        clear_optimizer_state(self.policy.optimizer)

    def pruned(self, k: int) -> bool:
        return self.pruned_tasks > k

    def end_retrain(self, k: int) -> None:
        clear_optimizer_state(self.policy.optimizer)

    @contextlib.contextmanager
    def view(self, k: int):
        import torch

        saved = {}
        with torch.no_grad():
            for name, p in actor_parameters(self.policy):
                if name in self.owners:
                    saved[name] = p.detach().clone()
                    p.mul_((self.owners[name] <= k).to(p.dtype))
        try:
            yield
        finally:
            with torch.no_grad():
                for name, p in actor_parameters(self.policy):
                    if name in saved:
                        p.copy_(saved[name])

    def resume_problem(self) -> str | None:
        if self.pruned_log_stds:
            return (
                "was trained by an earlier vcrl whose PackNet pruned the action log-stds as weights (reset to 1 at "
                "each pruning)"
            )
        return None

    def state_dict(self):
        import torch

        out = super().state_dict()
        out["frozen_rest"] = torch.tensor(self.frozen_rest)
        out["pruned_tasks"] = torch.tensor(self.pruned_tasks)
        out.update({f"owner.{n}": o for n, o in self.owners.items()})
        return out

    def load_state_dict(self, state) -> None:
        import torch

        super().load_state_dict(state)
        self.frozen_rest, self.pruned_tasks = bool(state["frozen_rest"]), int(state["pruned_tasks"])
        # an earlier vcrl pruned a per-position log-std table as a weight matrix: scored as it was, not resumed
        self.pruned_log_stds = "owner.log_std" in state
        self.owners = {n[len("owner.") :]: o.to(torch.int16) for n, o in state.items() if n.startswith("owner.")}
