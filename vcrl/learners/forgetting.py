"""``forgetting``: the study's forgetting model (thesis 4.2), one encoder trained on every task in turn with
nothing protecting the earlier ones: what continual learning is measured against."""

from __future__ import annotations

from vcrl.learners import Learner, register_learner


@register_learner
class Forgetting(Learner):
    """One encoder, fine-tuned task after task."""

    name = "forgetting"
    summary = "one encoder trained on every task in turn, unprotected"
    study = True
