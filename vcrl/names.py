"""The names vcrl's stages share, each list defined once (the tasks, the SRL learners and the continual-RL methods
have their registries: ``vcrl/envs/task.py``, ``vcrl/learners/``, ``vcrl/methods/``; the positions of a task
sequence their labels, ``sequence_labels``)."""

OBS_TYPES = ("numeric", "features", "srl", "csrl")  # what a PPO agent observes, ``--obs`` (thesis 4.1.3), in its order
IMAGE_OBS_TYPES = OBS_TYPES[1:]  # rendered, then turned into vectors by a ``vcrl.observers.VisionObserver``
DISTILL_LEARNERS = ("distill", "distill-ewc", "distill-replay", "distill-joint")  # beside the agent hypernetwork
HYPERFIT_LEARNERS = ("hypernetwork",) + DISTILL_LEARNERS  # ``vcrl hyperfit --learner``: the study's setting
ENCODER_OF = {"srl": "oracle", "csrl": "csrl"}  # the learner whose encoder an image-based observation comes through


def obs_label(obs: str, learner: str | None = None) -> str:
    """How an agent's observation is named in its directory, rows and tables: its observation type, or for an
    ``srl`` agent that observes another learner's latents than the oracle's, ``srl-LEARNER`` (``srl-ewc``)."""
    return obs if learner is None or learner == ENCODER_OF.get(obs) else f"{obs}-{learner}"


def obs_order(obs: str) -> tuple:
    """Sort key that lists observation types in the thesis's order (unknown names last)."""
    return (OBS_TYPES.index(obs) if obs in OBS_TYPES else len(OBS_TYPES), obs)


REPEAT_MARK = "@"  # a task's second time in a sequence is NAME@2, its third NAME@3 (sequence_labels)


def sequence_labels(tasks) -> list[str]:
    """A name per position of a task sequence, unique where a task comes back (as in Continual World's CW20): the
    task's own name the first time, ``NAME@N`` its N-th time. Files, rows and columns that belong to a position (a
    probe, a regenerated agent, a matrix column) carry the label; those that belong to a task (its dataset, its
    PPO agents) its name (``label_task``)."""
    seen: dict[str, int] = {}
    labels = []
    for task in tasks:
        seen[task] = seen.get(task, 0) + 1
        labels.append(task if seen[task] == 1 else f"{task}{REPEAT_MARK}{seen[task]}")
    return labels


def label_task(label: str) -> str:
    """The task a position's label (``sequence_labels``) names: ``reaching@2`` -> ``reaching``."""
    return label.split(REPEAT_MARK, 1)[0]


def unique_tasks(tasks) -> list[str]:
    """The tasks of a sequence, each once, in the order they first come (what needs a dataset and agents)."""
    return list(dict.fromkeys(tasks))
