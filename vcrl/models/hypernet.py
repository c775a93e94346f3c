"""A task-conditioned hypernetwork and its output regulariser with look-ahead (von Oswald et al. 2019).

``HyperNetwork(target_shapes)`` maps a learnable task embedding ``e_t`` (32-d, a new one
~N(0, 1) per task) through 256 -> 256 ReLU layers to every weight of a target network
(thesis Table 4.4). Continual learning protects earlier tasks with

    L = L_task(h(e_T)) + beta / (T - 1) * sum_{t<T} || h*(e_t) - h(e_t; Theta + dTheta) ||^2

where ``h*`` are the outputs frozen at the start of task T and ``dTheta`` is the candidate
Adam step on ``L_task``, held fixed (``adam_candidate_step``). The same class generates the
SRL encoder (CSRL) and, later, the PPO actor-critic.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.func import functional_call

from vcrl.checkpoints import RunError

EMBEDDING_DIM = 32  # thesis Table 4.4
HIDDEN = (256, 256)
CANDIDATE_CHUNK = 1 << 16  # entries per chunk of the candidate step: 256 kB of float32, within a core's L2


class HyperNetwork(nn.Module):
    """Task embedding -> the weights of a target network, as tensors of ``target_shapes``."""

    def __init__(
        self,
        target_shapes: list[tuple[int, ...]],
        embedding_dim: int = EMBEDDING_DIM,
        hidden: tuple[int, ...] = HIDDEN,
        target_init: torch.Tensor | None = None,
        output_scale: float = 0.01,
    ):
        """``target_init`` (num_outputs,): a usual initialisation of the target network. When given, the
        output layer's bias starts there and its weights are scaled by ``output_scale``, so the first
        generated weights have the scale of a normally initialised network instead of exploding
        through the 256-wide sum (the role of hyperfan init in hypnettorch)."""
        super().__init__()
        self.target_shapes = [tuple(s) for s in target_shapes]
        self.num_outputs = sum(math.prod(s) for s in self.target_shapes)
        widths = [embedding_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(widths[-1], self.num_outputs))
        self.net = nn.Sequential(*layers)
        if target_init is not None:
            with torch.no_grad():
                self.net[-1].weight.mul_(output_scale)
                self.net[-1].bias.copy_(target_init)
        self.embeddings = nn.ParameterList()
        self.embedding_dim = embedding_dim

    @property
    def num_tasks(self) -> int:
        return len(self.embeddings)

    def add_task(self, generator: torch.Generator | None = None) -> int:
        """A new embedding ~N(0, 1); returns its task index."""
        device = self.net[0].weight.device
        self.embeddings.append(nn.Parameter(torch.randn(self.embedding_dim, generator=generator).to(device)))
        return self.num_tasks - 1

    def theta(self) -> dict[str, torch.Tensor]:
        """The hypernetwork's own weights (not the embeddings), by name ("0.weight", ...)."""
        return dict(self.net.named_parameters())

    def flat(self, task: int, theta: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """(num_outputs,) generated weights of ``task``; ``theta`` overrides the hypernetwork's weights."""
        e = self.embeddings[task]
        return self.net(e) if theta is None else functional_call(self.net, theta, (e,))

    def flat_tasks(self, tasks: list[int]) -> torch.Tensor:
        """(len(tasks), num_outputs) generated weights of several tasks in one pass."""
        return self.net(torch.stack([self.embeddings[t] for t in tasks]))

    def forward(self, task: int, theta: dict[str, torch.Tensor] | None = None) -> list[torch.Tensor]:
        """The generated target weights of ``task``, shaped as ``target_shapes``."""
        flat, out, start = self.flat(task, theta), [], 0
        for shape in self.target_shapes:
            size = math.prod(shape)
            out.append(flat[start : start + size].view(shape))
            start += size
        return out

    @torch.no_grad()
    def frozen_targets(self, tasks: range | list[int]) -> dict[int, torch.Tensor]:
        """h*(e_t): the current outputs of ``tasks``, detached (taken at the start of a new task)."""
        return {t: self.flat(t).detach().clone() for t in tasks}


def task_position(tasks, task: str | int, owner: str) -> int:
    """The embedding index of ``task`` (a name of ``tasks`` or already an index)."""
    if isinstance(task, int):
        return task
    if task not in tasks:
        raise RunError(f"this {owner} knows the tasks {tasks}, not {task!r}")
    return tasks.index(task)


def adam_candidate_step(
    optimizer: torch.optim.Adam, params: dict[str, torch.Tensor], into: dict[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """The update Adam *would* apply to ``params`` from their current gradients, without applying it.

    Reads the optimizer's moments (zero before its first step) and returns ``dTheta`` detached. With
    ``into`` (a dict the caller keeps) the steps are written into its tensors, allocated on the first call
    and overwritten by the next: a fresh tensor the size of the output layer (372 MB for CSRL) would fault
    its pages in anew every training step.
    """
    group = next(g for g in optimizer.param_groups if any(p is q for p in params.values() for q in g["params"]))
    lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
    delta = {}
    for name, p in params.items():
        if p.grad is None:
            delta[name] = torch.zeros_like(p)
            continue
        state = optimizer.state.get(p, {})
        step = float(state.get("step", 0)) + 1
        g = p.grad.detach().reshape(-1)
        out = into.get(name) if into is not None else None
        if out is None or out.shape != g.shape or out.dtype != g.dtype or out.device != g.device:
            out = torch.empty_like(g)
            if into is not None:
                into[name] = out
        m, v = state.get("exp_avg"), state.get("exp_avg_sq")
        m = m.reshape(-1) if m is not None else torch.zeros_like(g)
        v = v.reshape(-1) if v is not None else torch.zeros_like(g)
        bias2, scale = math.sqrt(1 - beta2**step), -lr / (1 - beta1**step)
        # one sweep in cache-sized chunks: the output layer has ~93 M entries, and nine whole-tensor
        # passes over it cost more memory traffic than the arithmetic (measured in benchmarks/srl_throughput.py)
        for start in range(0, g.numel(), CANDIDATE_CHUNK):
            sl = slice(start, start + CANDIDATE_CHUNK)
            gc, chunk = g[sl], out[sl]
            torch.mul(v[sl], beta2, out=chunk)
            chunk.addcmul_(gc, gc, value=1 - beta2).sqrt_().div_(bias2).add_(eps)  # the denominator
            torch.div(torch.lerp(m[sl], gc, 1 - beta1), chunk, out=chunk).mul_(scale)  # m' / denom, scaled
        delta[name] = out.view_as(p)
    return delta


def output_regulariser(
    hnet: HyperNetwork,
    targets: dict[int, torch.Tensor],
    delta: dict[str, torch.Tensor] | None,
    beta: float,
) -> torch.Tensor:
    """beta / (T-1) * sum_t ||h*(e_t) - h(e_t; Theta + dTheta)||^2 over the earlier tasks in ``targets``."""
    if not targets:
        return hnet.net[0].weight.new_zeros(())
    # earlier embeddings stay as they were learnt: only Theta is pulled back toward h*. All earlier tasks go
    # through the network as one batch: the output layer's weights and their candidate step (most of the
    # memory traffic) are read once per step, not once per earlier task
    tasks = list(targets)
    embeddings = torch.stack([hnet.embeddings[t].detach() for t in tasks])
    stacked = torch.stack([targets[t] for t in tasks])
    return beta / len(tasks) * torch.sum((_shifted_output(hnet, embeddings, delta) - stacked) ** 2)


def _shifted_output(hnet: HyperNetwork, embedding: torch.Tensor, delta: dict[str, torch.Tensor] | None) -> torch.Tensor:
    """h(e; Theta + dTheta) without materialising Theta + dTheta for the (huge) output layer; ``embedding``
    (E,) or a batch (T, E) of them."""
    x, last = embedding, len(hnet.net) - 1
    for i, layer in enumerate(hnet.net):
        if not isinstance(layer, nn.Linear):
            x = layer(x)
            continue
        dw, db = (delta[f"{i}.weight"], delta[f"{i}.bias"]) if delta is not None else (None, None)
        if dw is None:
            x = layer(x)
        elif i == last:
            x = layer(x) + nn.functional.linear(x, dw, db)
        else:
            x = nn.functional.linear(x, layer.weight + dw, layer.bias + db)
    return x
