"""The names vcrl's stages share, each list defined once (the tasks have their registry: ``vcrl/envs/task.py``)."""

INPUTS = ("numeric", "features", "srl", "csrl")  # what a PPO agent observes (thesis 5.1), in the thesis's order
IMAGE_INPUTS = INPUTS[1:]  # rendered, then turned into vectors by a ``vcrl.observers.VisionObserver``
LEARNERS = ("oracle", "forgetting", "csrl")  # the SRL learners of ``vcrl encode`` (thesis 4.2)
ENCODER_OF = {"srl": "oracle", "csrl": "csrl"}  # the learner whose encoder an image-based input observes through


def input_order(obs: str) -> tuple:
    """Sort key that lists inputs in the thesis's order (unknown names last)."""
    return (INPUTS.index(obs) if obs in INPUTS else len(INPUTS), obs)


def learner_order(learner: str) -> tuple:
    """Sort key that lists the SRL learners in the thesis's order (unknown names last)."""
    return (LEARNERS.index(learner) if learner in LEARNERS else len(LEARNERS), learner)
