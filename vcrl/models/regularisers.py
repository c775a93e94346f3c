"""The continual-learning mechanisms of the SRL baselines, as plain tensor maths over one flat weight vector.

- **EWC** (Kirkpatrick et al. 2017, "Overcoming catastrophic forgetting in neural networks"), in its online
  form (Schwarz et al. 2018, "Progress & Compress"): after each task the diagonal Fisher ``F`` of the task's
  loss at the task's final weights ``theta*``; the running importance is ``F* = gamma F* + F`` and later
  tasks pay ``lambda * sum_i F*_i (theta_i - theta*_i)^2`` (Continual World's form, no 1/2, as the continual-RL
  EWC of ``vcrl.methods.ewc``). The SRL loss is one of pairs of points (the robotic priors), so it has no per-point
  loss: ``F`` is the squared gradient of each mini-batch's mean loss, averaged over the batches, about 1/B of a
  per-point empirical Fisher (B = 256 anchors) where the mean gradient is near 0; lambda is searched on that scale.
- **SI** (Zenke et al. 2017, "Continual learning through synaptic intelligence"): while a task trains, each
  weight's path integral ``omega_i = -sum_t g_i(t) dtheta_i(t)`` (the loss decrease it caused; ``g`` the
  task loss's gradient, ``dtheta`` the step taken); at the task's end its importance grows by
  ``omega_i / ((theta_i(end) - theta_i(start))^2 + xi)``, and later tasks pay
  ``c * sum_i Omega_i (theta_i - theta*_i)^2``.

Both penalties are quadratic, so their gradient is written out (:func:`quadratic_penalty`) and added to the
SRL gradient after it is clipped, as CSRL's output regulariser is (``vcrl.models.learners``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch


def flat(tensors: Iterable[torch.Tensor]) -> torch.Tensor:
    """The tensors' values as one detached (N,) vector, a copy."""
    return torch.cat([t.detach().reshape(-1) for t in tensors])


def diagonal_fisher(params: list[torch.Tensor], losses: Iterable[Callable[[], torch.Tensor]]) -> torch.Tensor:
    """The empirical diagonal Fisher of a loss: the mean over ``losses`` (one closure per mini-batch) of each
    weight's squared gradient, as one (N,) vector over ``params``."""
    total, count = None, 0
    for loss in losses:
        grads = torch.autograd.grad(loss(), params, allow_unused=True)
        squared = flat(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)) ** 2
        total = squared if total is None else total + squared
        count += 1
    if count == 0:
        raise ValueError("the Fisher needs at least one mini-batch")
    return total / count


def quadratic_penalty(
    theta: torch.Tensor, anchor: torch.Tensor, importance: torch.Tensor, strength: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(strength * sum_i importance_i (theta_i - anchor_i)^2, its gradient in theta)``: EWC's penalty with
    ``strength = lambda``, SI's with ``strength = c``."""
    gap = theta - anchor
    weighted = importance * gap
    return strength * torch.dot(weighted, gap), 2 * strength * weighted


def online_fisher(running: torch.Tensor, fisher: torch.Tensor, gamma: float) -> torch.Tensor:
    """Online EWC's running importance after a task whose Fisher is ``fisher``: ``gamma * running + fisher``."""
    return gamma * running + fisher


def si_path_step(omega: torch.Tensor, grad: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """SI's path integral after one optimiser step: ``omega - grad * step`` (``grad`` the task loss's gradient
    where the step started, ``step`` the change of the weights)."""
    return omega - grad * step


def si_importance(
    importance: torch.Tensor, omega: torch.Tensor, start: torch.Tensor, end: torch.Tensor, damping: float
) -> torch.Tensor:
    """SI's importance after a task that moved the weights from ``start`` to ``end`` along a path whose
    integral is ``omega``: ``max(0, importance + omega / ((end - start)^2 + damping))``, clamped at 0 as Zenke et
    al.'s code clamps it (a weight whose path went up the loss, omega < 0, is not pulled away from its anchor)."""
    return (importance + omega / ((end - start) ** 2 + damping)).clamp_min(0.0)
