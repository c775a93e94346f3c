"""Environment steps/s of vcrl's batched SAPIEN env vs the same loop written with pybullet.

Both loops use the same URDF (pybullet_data/kuka_iiwa/model.urdf), 5 physics substeps of
4 ms per 20 ms control step, velocity control of 3 joints, and read joint states and the
end-effector pose every step. Image runs render a 224x224 top-down frame per instance per
step (SAPIEN: lavapipe, vcrl's 'colour' camera pack; pybullet: TinyRenderer). Each configuration runs in
its own subprocess so its peak memory (max RSS) is its own.

    .venv/bin/python benchmarks/env_throughput.py            # prints JSON, then the ratios
    .venv/bin/python benchmarks/env_throughput.py --quick    # fewer steps

Goals (2 cores): numeric >= 1.0x pybullet, image >= 1.5x pybullet's image loop at
equal instance counts; peak memory of 100 numeric instances under 2 GB.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

INSTANCES = (1, 16, 100)


def steps_for(obs: str, n: int, quick: bool) -> int:
    frames = (400 if obs == "image" else 20_000) // (4 if quick else 1)
    return max(3, frames // n)


def run_vcrl(obs: str, n: int, steps: int) -> float:
    from vcrl.envs import make_vec_env

    env = make_vec_env("reaching", num_envs=n, obs_mode=obs, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    env.step(rng.uniform(-1, 1, (n, 3)))  # first frame compiles shaders: not timed
    started = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (n, 3)))
    return n * steps / (time.perf_counter() - started)


def run_pybullet(obs: str, n: int, steps: int) -> float:
    import pybullet as pb
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient

    urdf = pybullet_data.getDataPath() + "/kuka_iiwa/model.urdf"
    # numeric: all robots in one world (one stepSimulation); image: one world per robot,
    # since TinyRenderer draws every object of its world (the same split vcrl makes)
    worlds = [BulletClient(pb.DIRECT) for _ in range(n if obs == "image" else 1)]
    robots = []
    for k in range(n):
        c = worlds[k] if obs == "image" else worlds[0]
        if k == 0 or obs == "image":
            c.setAdditionalSearchPath(pybullet_data.getDataPath())
            c.setGravity(0, 0, -9.81)
            c.setTimeStep(0.004)
            c.loadURDF("plane.urdf")
        offset = [0, 0, 0] if obs == "image" else [10.0 * k, 0, 0]
        robot = c.loadURDF(urdf, offset, useFixedBase=True)
        for j, q in enumerate(np.deg2rad([0, 0, 0, 0, 90, 0, 0])):
            c.resetJointState(robot, j, q)
        robots.append((c, robot, offset))
    view = pb.computeViewMatrix([0, 0, 3], [0, 0, 0], [0, 1, 0])
    proj = pb.computeProjectionMatrixFOV(65, 1.0, 0.05, 10.0)
    rng = np.random.default_rng(0)

    def step():
        actions = rng.uniform(-1, 1, (n, 3)) * 2.0
        for (c, robot, _), a in zip(robots, actions):
            c.setJointMotorControlArray(
                robot, [0, 1, 3], pb.VELOCITY_CONTROL, targetVelocities=a.tolist(), forces=[300] * 3
            )
        for _ in range(5):
            for c in worlds:
                c.stepSimulation()
        for c, robot, _offset in robots:
            c.getJointStates(robot, range(7))
            c.getLinkState(robot, 6, computeForwardKinematics=True)
            if obs == "image":
                c.getCameraImage(224, 224, view, proj, renderer=pb.ER_TINY_RENDERER)

    step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    return n * steps / (time.perf_counter() - started)


def child(engine: str, obs: str, n: int, steps: int) -> None:
    rate = (run_vcrl if engine == "vcrl" else run_pybullet)(obs, n, steps)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"engine": engine, "obs": obs, "instances": n, "steps_per_s": rate, "peak_rss_mb": peak_mb}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a quarter of the steps")
    parser.add_argument("--child", nargs=4, metavar=("ENGINE", "OBS", "N", "STEPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        engine, obs, n, steps = args.child
        return child(engine, obs, int(n), int(steps))
    results = []
    for obs in ("numeric", "image"):
        for n in INSTANCES:
            for engine in ("vcrl", "pybullet"):
                steps = steps_for(obs, n, args.quick)
                out = subprocess.run(
                    [sys.executable, __file__, "--child", engine, obs, str(n), str(steps)],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                results.append(json.loads(out.stdout.strip().splitlines()[-1]))
                print(
                    f"# {engine:8s} {obs:7s} x{n:<3d} {results[-1]['steps_per_s']:9.1f} steps/s  "
                    f"{results[-1]['peak_rss_mb']:7.0f} MB",
                    file=sys.stderr,
                )
    by = {(r["engine"], r["obs"], r["instances"]): r for r in results}
    ratios = {
        f"{obs}_x{n}": by[("vcrl", obs, n)]["steps_per_s"] / by[("pybullet", obs, n)]["steps_per_s"]
        for obs in ("numeric", "image")
        for n in INSTANCES
    }
    report = {
        "results": results,
        "vcrl_over_pybullet": ratios,
        "peak_rss_mb_vcrl_numeric_x100": by[("vcrl", "numeric", 100)]["peak_rss_mb"],
        "goals": {"numeric_ratio_min": 1.0, "image_ratio_min": 1.5, "numeric_x100_peak_mb_max": 2048},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
