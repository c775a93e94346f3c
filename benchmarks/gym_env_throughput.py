"""Steps/s of the paths a user meets first: ``gym.make`` and SB3's ``make_vec_env``, against vcrl's batched env
at one instance and against the same iiwa loop written with pybullet, side by side in one run.

For reaching and pushing, each path in a process of its own, numeric observations, one instance, the same
random actions in [-1, 1] (drawn before the clock starts), a reset at every episode's end:

- ``gym.make``: ``gym.make("vcrl/Task-v0")`` as gymnasium builds it (its order-enforcing and passive-checker
  wrappers around vcrl's ``IiwaEnv``);
- ``unwrapped``: the same env without gymnasium's wrappers (``env.unwrapped``);
- ``sb3``: ``stable_baselines3.common.env_util.make_vec_env`` over the gymnasium id (a ``DummyVecEnv`` with
  SB3's ``Monitor``), what most SB3 users write;
- ``batch``: vcrl's ``IiwaBatch`` with one instance, the world every path above wraps;
- ``pybullet``: the same loop in pybullet (the iiwa URDF of pybullet_data, 5 substeps of 4 ms a control step,
  velocity control of 3 joints, joint states and the end-effector pose read every step; for pushing a 10 cm
  box on the floor in front of it, as vcrl's pushing has).

Goals (2 cores): ``gym.make`` within 10 % of ``batch`` (ratio >= 0.9), and ``gym.make`` at least pybullet's rate.

    .venv/bin/python benchmarks/gym_env_throughput.py           # prints JSON, then the ratios
    .venv/bin/python benchmarks/gym_env_throughput.py --quick   # a quarter of the steps
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "gym_env_throughput.json"
TASKS = ("reaching", "pushing")
PATHS = ("gym.make", "unwrapped", "sb3", "batch", "pybullet")
EPISODE = 250


def processor() -> str:
    with open("/proc/cpuinfo") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return f"{names[0]} x {len(names)}" if names else "unknown"


def _timed(step, reset, steps: int) -> float:
    """Steps/s of ``step(i)`` over ``steps`` steps, a ``reset()`` at every episode's end (inside the clock, as a
    user's loop pays it), after one untimed episode."""
    reset()
    for i in range(EPISODE):
        step(i)
    reset()
    started = time.perf_counter()
    for i in range(steps):
        step(i)
        if (i + 1) % EPISODE == 0:
            reset()
    return steps / (time.perf_counter() - started)


def run_vcrl(path: str, task: str, steps: int) -> float:
    import gymnasium as gym

    import vcrl.envs  # noqa: F401 - registers the gymnasium ids
    from vcrl.envs.task import gym_id
    from vcrl.envs.vec import IiwaBatch

    actions = np.random.default_rng(0).uniform(-1, 1, (steps + EPISODE, 3)).astype(np.float32)
    if path in ("gym.make", "unwrapped"):
        env = gym.make(gym_id(task))
        env = env.unwrapped if path == "unwrapped" else env
        return _timed(lambda i: env.step(actions[i]), lambda: env.reset(seed=0), steps)
    if path == "sb3":
        from stable_baselines3.common.env_util import make_vec_env

        venv = make_vec_env(gym_id(task), n_envs=1, seed=0)  # resets itself at an episode's end
        venv.reset()
        return _timed(lambda i: venv.step(actions[i : i + 1]), lambda: None, steps)
    batch = IiwaBatch(task, 1, "numeric", seed=0)
    return _timed(lambda i: batch.step(actions[i : i + 1]), batch.reset, steps)


def run_pybullet(task: str, steps: int) -> float:
    import pybullet as pb
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient

    c = BulletClient(pb.DIRECT)
    c.setAdditionalSearchPath(pybullet_data.getDataPath())
    c.setGravity(0, 0, -9.81)
    c.setTimeStep(0.004)
    c.loadURDF("plane.urdf")
    robot = c.loadURDF(pybullet_data.getDataPath() + "/kuka_iiwa/model.urdf", [0, 0, 0], useFixedBase=True)
    home = np.deg2rad([0, 0, 0, 0, 90, 0, 0])
    box = None
    if task == "pushing":
        shape = c.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.05] * 3)
        box = c.createMultiBody(0.1, shape, basePosition=[0.6, 0.0, 0.05])
    actions = np.random.default_rng(0).uniform(-1, 1, (steps + EPISODE, 3)) * 2.0

    def reset():
        for j, q in enumerate(home):
            c.resetJointState(robot, j, q)
        if box is not None:
            c.resetBasePositionAndOrientation(box, [0.6, 0.0, 0.05], [0, 0, 0, 1])

    def step(i):
        c.setJointMotorControlArray(
            robot, [0, 1, 3], pb.VELOCITY_CONTROL, targetVelocities=actions[i].tolist(), forces=[300] * 3
        )
        for _ in range(5):
            c.stepSimulation()
        c.getJointStates(robot, range(7))
        c.getLinkState(robot, 6, computeForwardKinematics=True)
        if box is not None:
            c.getBasePositionAndOrientation(box)

    return _timed(step, reset, steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a quarter of the steps")
    parser.add_argument("--child", nargs=3, metavar=("PATH", "TASK", "STEPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        path, task, steps = args.child[0], args.child[1], int(args.child[2])
        rate = run_pybullet(task, steps) if path == "pybullet" else run_vcrl(path, task, steps)
        print(json.dumps({"path": path, "task": task, "steps_per_s": rate}))
        return
    steps = 5_000 if args.quick else 20_000
    rates: dict[str, dict[str, float]] = {}
    for task in TASKS:
        for path in PATHS:
            out = subprocess.run(
                [sys.executable, __file__, "--child", path, task, str(steps)], capture_output=True, text=True
            )
            if out.returncode:
                raise SystemExit(f"{path} on {task} failed:\n{out.stderr[-2000:]}")
            rates.setdefault(task, {})[path] = json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"]
            print(f"# {task:9s} {path:10s} {rates[task][path]:8.0f} steps/s", file=sys.stderr, flush=True)
    ratios = {
        task: {
            "gym_over_batch": r["gym.make"] / r["batch"],
            "sb3_over_batch": r["sb3"] / r["batch"],
            "gym_over_pybullet": r["gym.make"] / r["pybullet"],
            "batch_over_pybullet": r["batch"] / r["pybullet"],
        }
        for task, r in rates.items()
    }
    report = {
        "processor": processor(),
        "steps": steps,
        "steps_per_s": rates,
        "ratios": ratios,
        "goals": {"gym_over_batch_min": 0.9, "gym_over_pybullet_min": 1.0},
    }
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    for task, r in ratios.items():
        print(
            f"{task:9s} gym.make / batch {r['gym_over_batch']:.2f} (goal >= 0.9), "
            f"sb3 / batch {r['sb3_over_batch']:.2f}, "
            f"gym.make / pybullet {r['gym_over_pybullet']:.2f} (goal >= 1.0), "
            f"batch / pybullet {r['batch_over_pybullet']:.2f}"
        )


if __name__ == "__main__":
    main()
