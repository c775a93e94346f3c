"""``multitask``: the reference, not a continual learner. One agent learns every position of the sequence at once,
the instances spread over them, for as many steps as the whole sequence takes (one phase)."""

from __future__ import annotations

from vcrl.methods import Method, register_method


@register_method
class Multitask(Method):
    """Every position at once: no task comes after another, so nothing is forgotten or transferred."""

    name = "multitask"
    summary = "every task at once, the reference"

    @classmethod
    def phases(cls, config) -> list[dict]:
        return [{"positions": list(range(len(config.tasks))), "start": 0, "end": config.steps}]

    @classmethod
    def check(cls, config) -> str | None:
        if config.num_envs < len(config.tasks):
            return (
                f"multitask spreads its instances over the {len(config.tasks)} positions: --num-envs must be at "
                f"least {len(config.tasks)}, got {config.num_envs}"
            )
        return None
