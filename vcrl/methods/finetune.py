"""``finetune``: nothing protects the earlier tasks; the agent simply goes on learning the next one (the lower
bound every method is measured against)."""

from __future__ import annotations

from vcrl.methods import Method, register_method


@register_method
class FineTune(Method):
    """Plain PPO through the tasks in turn: each task's training starts with a fresh optimiser state, no more."""

    name = "finetune"
    summary = "no protection"
