"""The scales of the study: every number of each, in one place (``vcrl run --scale``, sweeps' base numbers).

Each stage derives its own typed config from a ``Scale`` (its stage's ``config``); the ``paper`` scale holds
the thesis's values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vcrl.envs.task import STUDY_TASKS
from vcrl.learners import LEARNERS as LEARNER_REGISTRY
from vcrl.learners import ORDER as LEARNERS
from vcrl.learners import STUDY as STUDY_LEARNERS


@dataclass(frozen=True)
class Scale:
    """Every number of one scale of the study (thesis values in the ``paper`` scale)."""

    name: str
    description: str
    tasks: tuple[str, ...] = STUDY_TASKS
    seeds: int = 5  # PPO seeds per task for numeric agents
    vision_seeds: int = 5  # PPO seeds per task for each image-based observation
    numeric_steps: int = 1_000_000
    numeric_envs: int = 100
    numeric_snapshot_every: int = 100_000
    ppo_log_std_init: float | None = None  # every PPO agent's initial action log-std (None: each task's own)
    record_points: int = 250_000  # per task (train + validation)
    record_envs: int = 100
    encode_epochs: int = 50
    encode_seeds: int = 5
    learners: tuple[str, ...] = STUDY_LEARNERS  # the SRL learners of the encode stage (vcrl.learners)
    # replay: stored training points of each earlier task (vcrl/learners/replay.py's default)
    replay_points: int = LEARNER_REGISTRY.default_options("replay")["points"]
    probe_steps: int = 1  # ground-truth probe updates per SRL batch (EncodeConfig)
    vision_obs: tuple[str, ...] = ("features", "srl", "csrl")
    vision_steps: int = 1_000_000
    vision_envs: int = 100
    vision_snapshot_every: int = 100_000
    hyperfit_obs: tuple[str, ...] = ("numeric", "features", "srl", "csrl")
    hyperfit_epochs: int | None = None  # per task; None: the hyperfit stage's default
    hyperfit_seeds: int = 5  # hypernetwork seeds per observation type (thesis Figure 5.3: "over 5 training seeds")
    sequence_methods: tuple[str, ...] = ()  # one numeric agent through the task sequence per method and seed
    sequence_options: dict = field(default_factory=dict)  # {method: {option: value}} beside its defaults (vcrl.methods)
    learner_options: dict = field(
        default_factory=dict
    )  # {learner: {option: value}} beside replay_points (vcrl.learners)
    distill_learners: tuple[str, ...] = ()  # students distilled from the agents beside each hypernetwork fit
    eval_episodes: int = 100
    vision_eval_episodes: int = 100
    vision_eval_final_only: bool = False  # image-based agents: score only the final snapshot


SCALES = {
    "smoke": Scale(
        "smoke",
        "every stage on a few hundred points, in minutes on 2 cores: a check that the pipeline runs end to end; "
        "none of its numbers is a result (the demo scale shows the study's numeric and SRL effects, "
        "configs/cpu_vision.yaml its image-based agents)",
        seeds=1,
        vision_seeds=1,
        numeric_steps=1_000,
        numeric_envs=4,
        numeric_snapshot_every=1_000,
        record_points=1,
        record_envs=4,
        encode_epochs=1,
        encode_seeds=1,
        replay_points=100,  # of the ~800 training points a task
        vision_obs=("csrl",),
        vision_steps=500,
        vision_envs=2,
        vision_snapshot_every=500,
        hyperfit_obs=("csrl",),
        hyperfit_epochs=2,
        hyperfit_seeds=1,
        eval_episodes=2,
        vision_eval_episodes=1,
    ),
    "demo": Scale(
        "demo",
        "the README's main job, under 20 minutes on 2 cores: it shows numeric PPO learning both tasks, SRL latents "
        "that read the arm's state, CSRL keeping reaching where the forgetting model loses it, and one hypernetwork "
        "regenerating the numeric agents; its image-based agents get one PPO update each, so their rows check "
        "that the image path runs and are not a result (the image-based agents' result: configs/cpu_vision.yaml, "
        "docs/cpu-vision.md)",
        # numeric PPO: 10 instances give 180 PPO updates in 450k steps (100 instances, 18), the two agents side by
        # side, one core each (measured on 2 AMD EPYC cores, 2026-12: 350k steps leave pushing at success 0.00,
        # 300k reaching at 0.74); hyperfit: 8 epochs fit the numeric agents within 5 % (4 epochs: +7-8 %); image
        # agents: one PPO update of 4 instances each, which shows the stage run but not agents better than random
        # (docs/demo.md: what that would cost); the dataset: one batch-episode of 16 instances (13 for training,
        # 3 for validation), where 8 (6 and 2) left the probes' errors to which two episodes were validation
        seeds=1,
        vision_seeds=1,
        numeric_steps=450_000,
        numeric_envs=10,
        numeric_snapshot_every=90_000,
        record_points=3_984,
        record_envs=16,
        encode_epochs=5,
        encode_seeds=1,
        learners=LEARNERS,  # the study's three and the baselines beside them: about 2 minutes more than the three
        replay_points=200,  # 6 % of the 3,200 training points a task, as the paper scale's 1 %, about a batch
        probe_steps=30,
        vision_obs=("features", "srl", "csrl"),
        vision_steps=1_000,
        vision_envs=4,
        vision_snapshot_every=1_000,
        hyperfit_obs=("numeric",),
        hyperfit_epochs=8,
        hyperfit_seeds=1,
        eval_episodes=50,
        vision_eval_episodes=2,
        vision_eval_final_only=True,
    ),
    "paper": Scale(
        "paper",
        "the study's full setting (thesis chapter 4): 5 seeds, 1M steps per agent, 250k points per task, every "
        "result of thesis chapter 5 at its own scale; meant for a GPU machine",
    ),
}


# --- assumed rates: what each stage's ``estimate`` rests on ------------------------------------------
# measured on 2 CPU cores, 2026-12 (benchmarks/, docs/speed.md), except where a GPU figure is assumed; `vcrl run
# --dry-run` measures them on the machine at hand
NUMERIC_STEPS_PER_S_CPU = 3_100
IMAGE_FRAMES_PER_S_CPU = (
    130  # vision env at 100 instances: 128-148 steps/s (benchmarks/vision_env_throughput.py); record 110
)
IMAGE_FRAMES_PER_S_GPU = 1_500  # assumption for one modern GPU (rendering + fp16 backbone); not measured here
CSRL_STEP_S = {
    "cpu": 1.0,
    "gpu": 0.05,
}  # full-size CSRL step with look-ahead (benchmarks/srl_throughput.py: 0.97-1.03 s; GPU assumed)
ENCODER_STEP_S = {
    "cpu": 0.05,
    "gpu": 0.005,
}  # a one-encoder learner's step on one batch (benchmarks/srl_throughput.py: forgetting 0.033 s, si 0.046 s on 2 AMD
# EPYC cores; GPU assumed); replay's carries a second batch, multitask's one per task so far
HYPERFIT_STEP_S = {"cpu": 0.45, "gpu": 0.02}  # features-size agent hypernetwork step (README; GPU assumed)
