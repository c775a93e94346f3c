"""What protects an earlier task while one PPO agent learns the next: the methods of ``vcrl ppo --sequence``.

One agent (the study's actor-critic, ``vcrl.models.policy``) learns the tasks of a sequence one after the
other, the task given as a one-hot input (Continual World's setting, Wołczyk et al. 2021). Each method is
a ``Protection`` that the trainer calls at three moments: ``attach`` (hooks on the optimiser's step),
``end_task`` (after a task's training) and ``view`` (the weights a task is scored with). Only the actor is
protected, as Continual World protects it: the shared trunk, the policy head, the action layer and the
log-stds; the value head learns freely (it only serves training). A sequence agent has a log-std row per position
(``vcrl.models.policy.PositionStdActorCritic``): row ``k`` acts only on task ``k``'s states, so only task ``k``
makes it important.

- ``finetune``: nothing.
- ``l2``: ``coef * sum_i w_i (theta_i - theta*_i)^2`` towards the weights at the end of the last task, every
  earlier task adding 1 to the ``w`` of each weight it acts through (every one but the other positions' log-std
  rows; Continual World's L2, coefficient 1e5).
- ``ewc``: the same penalty with ``w`` the sum of the earlier tasks' diagonal Fishers of the Gaussian policy,
  ``F_i = E_s sum_a [(d mu_a / d theta_i)^2 + 2 (d sigma_a / d theta_i)^2] / sigma_a^2`` clipped below at
  1e-5 (Continual World's closed form; coefficient 1e4). With the state-independent log-std ``l_a`` of this
  actor, ``d sigma_a / d l_a = sigma_a``: a log-std's Fisher is 2; a per-position row's, ``l_{k,a}``, is 2 times
  the share of the states at position ``k`` (``d sigma_a / d l_{k,a} = onehot_k sigma_a``).
- ``packnet`` (Mallya & Lazebnik 2018): every weight matrix entry has an owner task. After task k (not the last)
  the smallest ``(K-k-1)/(K-k)`` of task k's entries are set to 0 and handed to task k+1 (an equal share for
  every task left); task k retrains on the rest, then its entries are frozen. Biases (and a single log-std) are
  frozen after the first task; a per-position log-std row learns only during its own task. Task j is scored with
  the entries owned by tasks ``<= j`` and the others at 0, so its actions are bitwise those it had when it was
  frozen.
- ``bc``: behaviour cloning of the earlier tasks' policies (the cloning term of CLEAR, Rolnick et al. 2019, and
  ClonEx, Wołczyk et al. 2022). At each task's end (not the last) the states EWC's Fisher would average over are
  kept with the policy's Gaussian at each, ``N(mu_old(s), sigma_old(s))``; every later step adds the gradient of
  ``coef * mean_s sum_a [log(sigma_a / sigma_old_a) + (sigma_old_a^2 + (mu_old_a - mu_a)^2) / (2 sigma_a^2) - 1/2]``,
  the KL from the kept policy to the current one, over a batch of kept states drawn with the agent's seed.

Penalty gradients are added after PPO's gradient is clipped (as the SRL baselines' are,
``vcrl.models.regularisers``); frozen entries get no gradient, and Adam's state is cleared at every task change
(Continual World's ``reset_optimizer_on_task_change``), so a frozen entry's update is exactly zero.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from vcrl.baselines import BC_BATCH, BC_COEF
from vcrl.models.regularisers import flat, quadratic_penalty

FISHER_FLOOR = 1e-5  # Continual World clips each weight's Fisher from below


def actor_parameters(policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """The parameters the policy's actions depend on (trunk, policy head, action layer, log-std), in order."""
    return [
        (name, p)
        for name, p in policy.named_parameters()
        if name.startswith(("mlp_extractor.shared.", "mlp_extractor.policy_net.", "action_net.")) or name == "log_std"
    ]


def _params(policy: nn.Module) -> list[nn.Parameter]:
    return [p for _, p in actor_parameters(policy)]


def action_means(policy: nn.Module, observations: torch.Tensor) -> torch.Tensor:
    """(N, 3) the deterministic actions' means of an SB3 ``ActorCriticPolicy`` (before clipping)."""
    features = policy.extract_features(observations, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


def action_log_stds(policy: nn.Module, observations: torch.Tensor) -> torch.Tensor:
    """(N, 3) each state's action log-stds: the row of its position for a ``PositionStdActorCritic``, else the one
    shared log-std."""
    log_std = policy.log_std
    return policy.position_log_std(observations) if log_std.ndim == 2 else log_std.expand(len(observations), -1)


class _ActionMeans(nn.Module):
    """A policy whose forward is its action means: what ``gaussian_fisher`` differentiates."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return action_means(self.policy, observations)


def gaussian_fisher(policy: nn.Module, observations: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """The diagonal Fisher of the Gaussian policy over ``observations``, as one flat vector over
    ``actor_parameters``: the mean over states of ``sum_a (d mu_a / d theta)^2 / sigma_a^2``, 2 for each log-std,
    clipped below at ``FISHER_FLOOR`` (Continual World's EWC)."""
    from torch.func import functional_call, jacrev, vmap

    named = actor_parameters(policy)
    means = {f"policy.{n}": p.detach() for n, p in named if n != "log_std"}
    log_std = policy.log_std.detach()
    per_position = log_std.ndim == 2  # PositionStdActorCritic: a row per position, chosen by the one-hot
    module = _ActionMeans(policy)

    def mu(weights: dict, obs: torch.Tensor) -> torch.Tensor:
        return functional_call(module, weights, (obs[None],))[0]

    total = {n: torch.zeros_like(p) for n, p in means.items()}
    for batch in observations.split(chunk):
        jac = vmap(jacrev(mu), in_dims=(None, 0))(means, batch)  # name -> (B, 3, *shape)
        with torch.no_grad():  # (B, 3): each state's sigma_a^2
            sigma2 = torch.exp(2 * action_log_stds(policy, batch))
        for n, g in jac.items():
            total[n] += (g**2 / sigma2.reshape(sigma2.shape + (1,) * (g.ndim - 2))).sum(dim=(0, 1))
    per_name = {n: t / len(observations) for n, t in total.items()}
    if per_position:
        share = (observations[:, -len(log_std) :] ** 2).mean(0)  # E_s onehot_k(s)^2
        per_name["policy.log_std"] = 2.0 * share[:, None].expand_as(log_std).to(log_std.dtype)
    else:
        per_name["policy.log_std"] = torch.full_like(log_std, 2.0)
    return flat(per_name[f"policy.{n}"] for n, _ in named).clamp_min(FISHER_FLOOR)


def clear_optimizer_state(optimizer: torch.optim.Optimizer) -> None:
    """Forget Adam's moments and step counts (a fresh optimiser on the same parameters, hooks kept)."""
    optimizer.state.clear()


class Protection:
    """No protection (``finetune``); the base of the others. Its state is tensors only (``state_dict``)."""

    pruned_log_stds = False  # PackNet state of an earlier vcrl that pruned the log-stds as weights: scored, not resumed

    def __init__(self, num_tasks: int):
        self.num_tasks = num_tasks
        self.task = 0  # the task being learnt
        self.finished = 0  # tasks whose training is over and consolidated (``end_task``, PackNet's ``end_retrain``)
        self._hooks: list = []

    def attach(self, policy: nn.Module) -> None:
        """Hook the policy's optimiser (again after a snapshot was loaded)."""
        for hook in self._hooks:
            hook.remove()
        self.policy = policy
        self._hooks = [policy.optimizer.register_step_pre_hook(lambda *_: self.before_step())]

    def before_step(self) -> None:
        """Called after PPO's gradient is clipped, before Adam steps."""

    def start_task(self, k: int) -> None:
        """Task ``k`` begins: a fresh optimiser state."""
        self.task = k
        clear_optimizer_state(self.policy.optimizer)

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        """Task ``k``'s training is over; ``observations``: states of it under the current policy (EWC's Fisher)."""

    def pruned(self, k: int) -> bool:
        """Whether task ``k``'s weights were pruned (PackNet)."""
        return False

    def end_retrain(self, k: int) -> None:
        """Task ``k``'s retraining is over."""

    @contextlib.contextmanager
    def view(self, k: int):
        """The weights task ``k`` is scored with, inside the block."""
        yield

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"task": torch.tensor(self.task), "finished": torch.tensor(self.finished)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.task, self.finished = int(state["task"]), int(state["finished"])

    def penalty(self) -> torch.Tensor:
        """The penalty the current weights pay (0 without one)."""
        return torch.zeros(())


class Quadratic(Protection):
    """``coef * sum_i w_i (theta_i - theta*_i)^2`` over the actor's weights: L2 (w = 1 per earlier task) and EWC
    (w = the earlier tasks' Fishers), Continual World's penalty, anchored at the end of the last task."""

    def __init__(self, num_tasks: int, coef: float):
        super().__init__(num_tasks)
        self.coef = coef
        self.anchor: torch.Tensor | None = None
        self.importance: torch.Tensor | None = None

    def task_importance(self, k: int, observations: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        if k >= self.num_tasks - 1:
            return  # no task comes after the last one to protect it from
        fresh = self.task_importance(k, observations)
        self.importance = fresh if self.importance is None else self.importance + fresh
        self.anchor = flat(_params(self.policy))

    def penalty(self) -> torch.Tensor:
        if self.anchor is None:
            return torch.zeros(())
        return quadratic_penalty(flat(_params(self.policy)), self.anchor, self.importance, self.coef)[0]

    def before_step(self) -> None:
        if self.anchor is None:
            return
        params = _params(self.policy)
        _, grad = quadratic_penalty(flat(params), self.anchor, self.importance, self.coef)
        offset = 0
        for p in params:
            n = p.numel()
            g = grad[offset : offset + n].view_as(p)
            p.grad = g.clone() if p.grad is None else p.grad + g
            offset += n

    def state_dict(self) -> dict[str, torch.Tensor]:
        out = super().state_dict()
        if self.anchor is not None:
            out.update(anchor=self.anchor, importance=self.importance)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.anchor, self.importance = state.get("anchor"), state.get("importance")


class L2(Quadratic):
    """Every weight equally important: 1 per earlier task that acts through it."""

    def task_importance(self, k: int, observations: torch.Tensor) -> torch.Tensor:
        ones = []
        for name, p in actor_parameters(self.policy):
            one = torch.ones_like(p.detach())
            if name == "log_std" and p.ndim == 2:  # a row per position: task k acts through row k only
                one[torch.arange(len(p)) != k] = 0.0
            ones.append(one)
        return flat(ones)


class EWC(Quadratic):
    """Each weight as important as the policy's Fisher on the earlier tasks' states says."""

    def task_importance(self, k: int, observations: torch.Tensor) -> torch.Tensor:
        return gaussian_fisher(self.policy, observations)


class PackNet(Protection):
    """Mallya & Lazebnik's PackNet over the actor's weight matrices (see the module's docstring)."""

    def attach(self, policy: nn.Module) -> None:
        super().attach(policy)
        if not hasattr(self, "owners"):
            self.owners = {  # the weight matrices (not a per-position log-std table: its row k is task k's)
                n: torch.zeros(p.shape, dtype=torch.int16)
                for n, p in actor_parameters(policy)
                if p.ndim == 2 and n != "log_std"
            }
            self.frozen_rest = False  # biases and log-stds, after the first task
            self.pruned_tasks = 0  # tasks 0 .. pruned_tasks - 1 were pruned

    def before_step(self) -> None:
        for name, p in actor_parameters(self.policy):
            if p.grad is None:
                continue
            if name in self.owners:
                p.grad.mul_((self.owners[name] == self.task).to(p.grad.dtype))
            elif name == "log_std" and p.ndim == 2:  # a row per position: only the current task's learns
                p.grad[torch.arange(len(p)) != self.task] = 0.0
            elif self.frozen_rest:
                p.grad.zero_()

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        """Freeze biases (a single log-std too); before the last task, prune task ``k``'s weight entries (then it
        retrains)."""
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

    def state_dict(self) -> dict[str, torch.Tensor]:
        out = super().state_dict()
        out["frozen_rest"] = torch.tensor(self.frozen_rest)
        out["pruned_tasks"] = torch.tensor(self.pruned_tasks)
        out.update({f"owner.{n}": o for n, o in self.owners.items()})
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.frozen_rest, self.pruned_tasks = bool(state["frozen_rest"]), int(state["pruned_tasks"])
        # an earlier vcrl pruned a per-position log-std table as a weight matrix: scored as it was, not resumed
        self.pruned_log_stds = "owner.log_std" in state
        self.owners = {n[len("owner.") :]: o.to(torch.int16) for n, o in state.items() if n.startswith("owner.")}


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> torch.Tensor:
    """(N,) ``KL(N(mean_p, exp(log_std_p)) || N(mean_q, exp(log_std_q)))`` of diagonal Gaussians, summed over the
    last dimension."""
    var_p, var_q = torch.exp(2 * log_std_p), torch.exp(2 * log_std_q)
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5).sum(-1)


class Cloning(Protection):
    """Behaviour cloning of the earlier tasks' policies on states kept from them (see the module's docstring)."""

    def __init__(self, num_tasks: int, coef: float, seed: int = 0, batch: int = BC_BATCH):
        super().__init__(num_tasks)
        self.coef, self.batch = coef, batch
        self.kept: dict[str, torch.Tensor] = {}  # states, means, log_stds: every earlier task's, one after another
        self.generator = torch.Generator().manual_seed(seed)

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        if k >= self.num_tasks - 1:
            return  # no task comes after the last one to protect it from
        with torch.no_grad():
            fresh = {
                "states": observations,
                "means": action_means(self.policy, observations),
                "log_stds": action_log_stds(self.policy, observations),
            }
        self.kept = {n: torch.cat([self.kept[n], t]) if self.kept else t for n, t in fresh.items()}

    def penalty(self, chosen: torch.Tensor | None = None) -> torch.Tensor:
        """``coef`` times the mean KL from the kept policies to the current one over the kept states (``chosen``:
        their indices; all of them by default)."""
        if not self.kept:
            return torch.zeros(())
        states, means, log_stds = (t if chosen is None else t[chosen] for t in self.kept.values())
        now = gaussian_kl(means, log_stds, action_means(self.policy, states), action_log_stds(self.policy, states))
        return self.coef * now.mean()

    def before_step(self) -> None:
        if not self.kept:
            return
        count = len(self.kept["states"])
        chosen = torch.randint(count, (min(self.batch, count),), generator=self.generator)
        params = _params(self.policy)
        with torch.enable_grad():
            grads = torch.autograd.grad(self.penalty(chosen.to(self.kept["states"].device)), params, allow_unused=True)
        for p, g in zip(params, grads):
            if g is not None:
                p.grad = g if p.grad is None else p.grad + g

    def state_dict(self) -> dict[str, torch.Tensor]:
        return (
            super().state_dict()
            | {f"kept.{n}": t for n, t in self.kept.items()}
            | {"generator": self.generator.get_state()}
        )

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.kept = {n[len("kept.") :]: t for n, t in state.items() if n.startswith("kept.")}
        self.generator.set_state(state["generator"])


def make_protection(
    method: str, num_tasks: int, l2_coef: float, ewc_coef: float, bc_coef: float = BC_COEF, seed: int = 0
) -> Protection:
    """The ``Protection`` of ``method`` (``finetune`` and ``multitask`` have none); ``seed`` draws ``bc``'s
    batches."""
    if method == "bc":
        return Cloning(num_tasks, bc_coef, seed)
    if method == "l2":
        return L2(num_tasks, l2_coef)
    if method == "ewc":
        return EWC(num_tasks, ewc_coef)
    if method == "packnet":
        return PackNet(num_tasks)
    return Protection(num_tasks)
