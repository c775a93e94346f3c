"""The study's setting with the field's baselines: one policy network distilled task after task from the stored
agents, beside the agent hypernetwork (``vcrl hyperfit --learner distill|distill-ewc|distill-replay|distill-joint``).

The study's continual RL learns from one stored agent per task (the best snapshot, ``vcrl.agents.best_agents``);
the hypernetwork regresses onto their weights. A distilled student learns their behaviour instead (policy
distillation, Rusu et al. 2016): the study's actor-critic with the task's position as a one-hot input after the
observation, trained to output each agent's action means on states that agent visits (one episode of every
instance under its sampled actions; for Gaussian policies of one standard deviation the KL divergence is the
squared difference of the means over twice the variance, so their mean squared error). The same inputs and the
same epochs as the hypernetwork (``vcrl.models.agent_hypernet``: epochs of 25 steps, Adam at 3e-3 decaying x0.25
every 5 epochs, gradient clip 5), a batch of 256 states a step:

- ``distill``: each task in turn, nothing protecting the earlier ones (fine-tuning);
- ``distill-ewc``: with Continual World's EWC (``vcrl.methods.ewc.EWC``: the policy's Fisher on each task's
  states, coefficient 1e4);
- ``distill-replay``: with a coreset of each earlier task's states and their agent's actions (2,000 per task, as
  the SRL replay keeps), a batch of 256 stored states split over the earlier tasks beside each batch of the
  current one, the step following ``(L_k + mean_j L_j) / 2``;
- ``distill-joint``: every task so far at once, a batch of each, the step following ``mean_j L_j`` (the reference).

    RUN/hyperfit/OBS-LEARNER-seedS/
        manifest.json        config, target agents, per task its final loss, status
        after_task/K.pt      the student right after task K (and EWC's state): a row of its continual-learning matrix

A fit interrupted between tasks resumes at the task it stopped in.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from vcrl.agents import Target, _stub_vec_env, load_snapshot, new_model
from vcrl.checkpoints import RunError, atomic_path, package_versions, read_manifest, source_commit, write_json
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.vec import IiwaBatch, with_task_input
from vcrl.learners import LEARNERS
from vcrl.methods import Method, default_options
from vcrl.methods._actor import action_means
from vcrl.methods.ewc import EWC
from vcrl.models.agent_hypernet import EPOCHS, GRADIENT_CLIP, LEARNING_RATE, STEP_EPOCHS, STEP_GAMMA, STEPS_PER_EPOCH
from vcrl.names import DISTILL_LEARNERS, sequence_labels
from vcrl.run_dir import AFTER_TASK, MANIFEST

BATCH = 256
TEACHER_SEED = 2_000_029  # the teachers' episodes: never a training or evaluation seed
TEACHER_INSTANCES = 100  # one episode of each: 25,000 states a task


@dataclass
class DistillConfig:
    """Everything that decides a distillation fit; stored in its manifest."""

    obs: str
    tasks: list[str]
    seed: int = 0
    learner: str = "distill"
    epochs: int = EPOCHS
    steps_per_epoch: int = STEPS_PER_EPOCH
    ewc_coef: float = default_options("ewc")["coef"]  # vcrl.methods.ewc's
    replay_points: int = LEARNERS.default_options("replay")["points"]  # as the SRL replay's (vcrl.learners)
    teacher_instances: int = TEACHER_INSTANCES  # one episode of each: the states of each task
    device: str = "cpu"

    def fingerprint(self) -> dict:
        """The fields that make two fits the same (the device does not)."""
        return {k: v for k, v in asdict(self).items() if k != "device"}

    def validate(self) -> None:
        if self.learner not in DISTILL_LEARNERS:
            raise RunError(
                f"unknown distillation learner {self.learner!r}: choose one of {', '.join(DISTILL_LEARNERS)}"
            )
        if min(self.epochs, self.steps_per_epoch, self.replay_points, self.teacher_instances) < 1:
            raise RunError(
                "--epochs, --steps-per-epoch, the replay points and the teachers' instances must be positive"
            )


def mse(student, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The distillation loss: the mean squared difference of the student's action means and the agent's."""
    return torch.mean((action_means(student, observations) - actions) ** 2)


def step_loss(learner: str, losses: list[torch.Tensor]) -> torch.Tensor:
    """The loss a step follows from the losses of the tasks in its batch, the current task's last:
    ``distill-replay`` ``(L_k + mean_j L_j) / 2`` (after the first task), ``distill-joint`` ``mean_j L_j``, else
    ``L_k``."""
    if learner == "distill-joint":
        return torch.stack(losses).mean()
    if learner == "distill-replay" and len(losses) > 1:
        return (losses[-1] + torch.stack(losses[:-1]).mean()) / 2
    return losses[-1]


def teacher_data(
    run: Path, target: Target, agent_config: dict, position: int, num_positions: int, instances: int = TEACHER_INSTANCES
):
    """(observations with the position's one-hot, the agent's action means on them) over one episode of
    ``instances`` instances under the agent's sampled actions, as float32 tensors."""
    from vcrl.devices import resolve_device
    from vcrl.observers import agent_observer

    teacher = load_snapshot(run / target.snapshot, device="cpu")
    observer = agent_observer(run, agent_config, resolve_device("auto"))
    batch = IiwaBatch(target.task, instances, agent_config["obs"], seed=TEACHER_SEED + position, observer=observer)
    obs, _ = batch.reset()
    seen = []
    for _ in range(EPISODE_STEPS):
        seen.append(obs)
        action, _ = teacher.predict(obs, deterministic=False)
        obs, _, _, _ = batch.step(action)
    batch.close()
    states = np.concatenate(seen)
    with torch.no_grad():
        labels = action_means(teacher.policy, torch.as_tensor(states, dtype=torch.float32))
    return torch.as_tensor(with_task_input(states, position, num_positions), dtype=torch.float32), labels


def fit_distilled(run: Path, config: DistillConfig, targets: list[Target], directory: Path, progress: bool) -> Path:
    """Fit (or resume) the student over ``config.tasks``' agents ``targets``; returns ``directory``."""
    from vcrl.processes import torch_threads

    config.validate()
    threads = 1 if config.obs == "numeric" else torch.get_num_threads()  # the small MLP: one thread, as PPO's
    with torch_threads(threads):
        return _fit(run, config, targets, directory, progress)


def _fit(run: Path, config: DistillConfig, targets: list[Target], directory: Path, progress: bool) -> Path:
    from tqdm import tqdm

    labels = sequence_labels(config.tasks)
    k_all = len(config.tasks)
    agent_configs = [_agent_config(run, t, config.obs) for t in targets]
    data = [
        teacher_data(run, t, c, k, k_all, config.teacher_instances)
        for k, (t, c) in enumerate(zip(targets, agent_configs))
    ]
    torch.manual_seed(config.seed)
    student = new_model(_stub_vec_env(data[0][0].shape[1]), seed=config.seed).policy
    student.optimizer = torch.optim.Adam(student.parameters(), lr=LEARNING_RATE)
    if config.learner == "distill-ewc":
        protection = EWC(k_all, EWC.Options(coef=config.ewc_coef))
    else:
        protection = Method(k_all)
    protection.attach(student)
    manifest = _manifest(directory, config, targets)
    done = manifest["tasks_done"]
    if done:
        saved = torch.load(directory / AFTER_TASK / f"{done - 1}.pt", map_location="cpu", weights_only=True)
        student.load_state_dict(saved["student"])
        protection.load_state_dict(saved["method"])
    rng = np.random.default_rng(config.seed)
    coresets = [rng.choice(len(x), min(config.replay_points, len(x)), replace=False) for x, _ in data]
    for k in range(done, k_all):
        started = time.perf_counter()
        protection.start_task(k)  # a fresh optimiser state, as the hypernetwork starts each task
        for group in student.optimizer.param_groups:
            group["lr"] = group["initial_lr"] = LEARNING_RATE
        scheduler = torch.optim.lr_scheduler.StepLR(student.optimizer, STEP_EPOCHS * config.steps_per_epoch, STEP_GAMMA)
        steps = config.epochs * config.steps_per_epoch
        last = None
        for _ in tqdm(range(steps), desc=f"{config.learner} {labels[k]}", disable=not progress, unit="step"):
            losses = [
                mse(student, *_batch(data[j], rng, _pool(config, j, k, coresets))) for j in _tasks_in_step(config, k)
            ]
            loss = step_loss(config.learner, losses)
            student.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(student.parameters(), GRADIENT_CLIP)
            student.optimizer.step()  # EWC's hook adds its penalty's gradient first
            scheduler.step()
            last = float(losses[-1].detach())
        if config.learner == "distill-ewc" and k < k_all - 1:  # the Fisher of every task but the last
            x, _ = data[k]
            protection.end_task(
                k, x[torch.as_tensor(rng.choice(len(x), min(protection.options.states, len(x)), replace=False))]
            )
        protection.finished = k + 1
        with atomic_path(directory / AFTER_TASK / f"{k}.pt") as tmp:
            torch.save(
                {"tasks": config.tasks[: k + 1], "student": student.state_dict(), "method": protection.state_dict()},
                tmp,
            )
        manifest["losses"].append({"task": labels[k], "final_loss": last, "seconds": time.perf_counter() - started})
        manifest["tasks_done"] = k + 1
        write_json(directory / MANIFEST, manifest)
    manifest.update(status="finished", finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
    write_json(directory / MANIFEST, manifest)
    return directory


def _tasks_in_step(config: DistillConfig, k: int) -> list[int]:
    """The tasks a step of task ``k`` draws a batch from, the current one last."""
    if config.learner in ("distill-replay", "distill-joint"):
        return list(range(k + 1))
    return [k]


def _pool(config: DistillConfig, j: int, k: int, coresets: list[np.ndarray]) -> np.ndarray | None:
    """Where task ``j``'s batch comes from during task ``k``: replay's coreset for an earlier task, else every state."""
    return coresets[j] if config.learner == "distill-replay" and j < k else None


def _batch(task_data, rng: np.random.Generator, coreset: np.ndarray | None):
    """A batch of ``BATCH`` states and their agent's actions, from the task's states or only its ``coreset``."""
    x, y = task_data
    pool = np.arange(len(x)) if coreset is None else coreset
    index = torch.as_tensor(rng.choice(pool, BATCH, replace=len(pool) < BATCH))
    return x[index], y[index]


def _agent_config(run: Path, target: Target, obs: str) -> dict:
    from vcrl.run_dir import RunDir

    return read_manifest(RunDir(run).agent(target.task, obs, target.seed))["config"]


def _manifest(directory: Path, config: DistillConfig, targets: list[Target]) -> dict:
    """The fit's manifest: an interrupted one's (with its finished tasks), or a new one."""
    path = directory / MANIFEST
    if path.is_file():
        manifest = read_manifest(directory)
        done = [k for k in range(manifest.get("tasks_done", 0)) if (directory / AFTER_TASK / f"{k}.pt").is_file()]
        manifest["tasks_done"] = len(done)
        manifest["losses"] = manifest.get("losses", [])[: len(done)]
        return manifest
    directory.mkdir(parents=True, exist_ok=True)
    manifest = {
        "stage": "hyperfit",
        "config": config.fingerprint(),
        "targets": [asdict(t) for t in targets],
        "status": "running",
        "tasks_done": 0,
        "losses": [],
        "hyperparameters": {
            "batch": BATCH,
            "learning_rate": LEARNING_RATE,
            "step_decay_epochs": STEP_EPOCHS,
            "step_decay_gamma": STEP_GAMMA,
            "gradient_clip": GRADIENT_CLIP,
            "teacher_states": config.teacher_instances * EPISODE_STEPS,
        },
        "versions": package_versions(),
        "source": source_commit(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(path, manifest)
    return manifest
