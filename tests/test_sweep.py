"""`vcrl sweep`: grid expansion, the local and Ray executors, retries of killed workers, bad sweep files."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import yaml

from vcrl.checkpoints import RunError
from vcrl.run_dir import snapshots
from vcrl.sweep import load_sweep, parse_sweep, run_sweep

VCRL = [sys.executable, "-m", "vcrl.cli"]
# 2 seeds x 2 observation types at smoke scale, one task, with a hyperfit of the numeric agents
SMALL = {
    "scale": "smoke",
    "tasks": ["reaching"],
    "obs": ["numeric", "features"],
    "seeds": 2,
    "hyperfit": ["numeric"],
    "recording": False,  # the slow SRL sweep writes one; the smoke pipeline test checks its content
    "overrides": {
        "numeric_steps": 6000,
        "numeric_snapshot_every": 1000,
        "vision_steps": 250,
        "vision_envs": 1,
        "vision_snapshot_every": 250,
        "vision_eval_final_only": True,
        "eval_episodes": 2,
    },
}
VICTIM = "ppo-reaching-numeric-seed1"  # the job whose worker each sweep kills once it has a snapshot past the start


def _sweep_killing_one_worker(config: Path, directory: Path, executor: str) -> tuple[subprocess.CompletedProcess, int]:
    """Run `vcrl sweep`; SIGKILL the victim's worker after its first snapshot past step 0."""
    args = VCRL + ["sweep", "--config", str(config), "--dir", str(directory), "--executor", executor, "--cpus", "2"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    marker = directory / "sweep" / "jobs" / f"{VICTIM}.json"
    agent = directory / "ppo" / "reaching-numeric-seed1"
    killed_at, deadline = -1, time.time() + 900
    while proc.poll() is None and time.time() < deadline:
        if killed_at < 0 and marker.is_file():
            m = json.loads(marker.read_text())
            taken = [step for step, _ in snapshots(agent)]
            if m["status"] == "running" and m["attempt"] == 1 and taken and taken[-1] >= 1000:
                os.kill(m["pid"], signal.SIGKILL)
                killed_at = taken[-1]
        time.sleep(0.02)
    out, _ = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(args, proc.returncode, out), killed_at


@pytest.fixture(scope="module")
def sweep_config(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    config = root / "sweep.yaml"
    config.write_text(yaml.safe_dump({"directory": str(root / "unused"), **SMALL}))
    return config


def _swept(config: Path, executor: str) -> tuple[Path, str, int]:
    directory = config.parent / executor
    done, killed_at = _sweep_killing_one_worker(config, directory, executor)
    assert done.returncode == 0, done.stdout[-3000:]
    return directory, done.stdout, killed_at


@pytest.fixture(scope="module")
def local_sweep(sweep_config):
    """The small sweep run by the local executor, losing a worker."""
    return _swept(sweep_config, "local")


@pytest.fixture(scope="module")
def ray_sweep(sweep_config):
    """The same sweep on a local Ray instance (2 CPUs), losing a worker."""
    return _swept(sweep_config, "ray")


def _files(directory: Path) -> set[str]:
    skip = ("sweep/logs/", "logs/")  # logs hold timings and pids
    return {
        str(p.relative_to(directory))
        for p in directory.rglob("*")
        if p.is_file() and not any(part in str(p.relative_to(directory)) for part in skip)
    }


def _scores(directory: Path) -> dict:
    with open(directory / "eval" / "ppo" / "ppo_eval.csv", newline="") as f:
        return {(r["agent"], r["step"]): r["mean_distance_m"] for r in csv.DictReader(f)}


@pytest.mark.slow  # ~110 s more: a Ray instance beside the local sweep
def test_local_and_ray_executors_produce_the_same_artefacts(local_sweep, ray_sweep):
    local, ray = local_sweep[0], ray_sweep[0]
    assert _files(local) == _files(ray)
    for agent in (
        "reaching-numeric-seed0",
        "reaching-numeric-seed1",
        "reaching-features-seed0",
        "reaching-features-seed1",
    ):
        assert [s for s, _ in snapshots(local / "ppo" / agent)] == [s for s, _ in snapshots(ray / "ppo" / agent)]
    a, b = _scores(local), _scores(ray)
    assert a.keys() == b.keys()
    untouched = [k for k in a if not k[0].endswith("numeric-seed1")]  # the killed agent resumed at another point
    assert len(untouched) >= 6 and all(a[k] == b[k] for k in untouched)  # same seeds, same numbers on both executors
    for directory in (local, ray):
        assert (directory / "hyperfit" / "numeric-seed0" / "agents" / "reaching").is_dir()
        assert (directory / "eval" / "comparison.png").is_file()


@pytest.mark.slow  # ~100 s a sweep: the fast suite's real sweep is the killed-driver test below
@pytest.mark.parametrize("executor", ["local", "ray"])
def test_a_killed_worker_is_retried_from_its_last_snapshot(executor, request):
    directory, out, killed_at = request.getfixturevalue(f"{executor}_sweep")
    assert killed_at >= 1000, f"{executor}: the victim was never caught running"
    manifest = json.loads((directory / "sweep.json").read_text())
    victim = manifest["jobs"][VICTIM]
    assert victim["status"] == "finished" and victim["attempts"] == 2, (executor, victim)
    assert victim["resumed_from"] >= killed_at  # continued from a snapshot, not from scratch
    assert f"[{VICTIM}] failed" in out and "retrying" in out
    assert all(j["status"] == "finished" for j in manifest["jobs"].values())
    assert [s for s, _ in snapshots(directory / "ppo" / "reaching-numeric-seed1")][-1] == 6000
    others = [j for k, j in manifest["jobs"].items() if k != VICTIM]
    assert all(j["attempts"] == 1 for j in others)  # one process per job: no other job was hit


@pytest.mark.slow
def test_the_sweep_directory_reads_as_a_whole_and_finished_jobs_never_run_again(sweep_config, local_sweep):
    config, directory = sweep_config, local_sweep[0]
    report = (directory / "report.md").read_text()
    assert (
        "sweep report" in report and "| reaching | numeric | 2 |" in report and "| reaching | features | 2 |" in report
    )
    assert " ± " in report  # mean ± std over the sweep's seeds
    stamps = {p: p.stat().st_mtime_ns for p in (directory / "ppo").rglob("*.zip")}
    lines: list[str] = []
    manifest = run_sweep(load_sweep(config, directory), "local", cpus=2, echo=lines.append)
    assert "8 finished before, 0 to run" in lines[0]
    assert all(j["attempts"] == (2 if k == VICTIM else 1) for k, j in manifest["jobs"].items())
    assert stamps == {p: p.stat().st_mtime_ns for p in (directory / "ppo").rglob("*.zip")}
    rebuilt = subprocess.run(VCRL + ["report", str(directory)], check=False, capture_output=True, text=True)
    assert rebuilt.returncode == 0 and (directory / "report.md").read_text() == report


def test_jobs_wait_for_what_they_need():
    sweep = parse_sweep(
        {
            "directory": "x",
            "tasks": ["reaching", "pushing"],
            "obs": ["numeric", "srl", "csrl"],
            "seeds": 2,
            "learners": ["oracle", "forgetting", "csrl"],
            "hyperfit": ["csrl"],
            "overrides": {"hyperfit_seeds": 2},
            "resources": {"encode": {"cpus": 2, "gpus": 1}},
        }
    )
    jobs = sweep.jobs()
    order = list(jobs)
    for job in jobs.values():  # every job comes after what it needs
        assert all(order.index(d) < order.index(job.id) for d in job.deps), job
    assert jobs["record-pushing"].deps == ("ppo-pushing-numeric-seed0",)
    assert set(jobs["encode-forgetting-seed0"].deps) == {"record-reaching", "record-pushing"}
    assert jobs["ppo-reaching-srl-seed1"].deps == ("encode-oracle-seed0",)  # encoder seed = seed mod encode_seeds
    assert jobs["ppo-pushing-csrl-seed0"].deps == ("encode-csrl-seed0",)
    assert (
        set(jobs["eval-agents"].deps) == {j for j in jobs if j.startswith("ppo-")}
        and len(jobs["eval-agents"].deps) == 12
    )
    fits = [j for j in jobs if jobs[j].kind == "hyperfit"]  # one per observation type and hypernetwork seed
    assert fits == ["hyperfit-csrl-seed0", "hyperfit-csrl-seed1"] and [jobs[j].args["seed"] for j in fits] == [0, 1]
    assert all(jobs[j].deps == ("eval-agents",) for j in fits)
    assert set(fits) <= set(jobs["eval"].deps) and set(jobs["rerun"].deps) == {"eval", "encode-summary"}
    assert set(jobs["report"].deps) == {"eval", "encode-summary", "rerun"}
    assert (jobs["encode-csrl-seed0"].cpus, jobs["encode-csrl-seed0"].gpus) == (2, 1)
    assert (jobs["ppo-reaching-srl-seed0"].cpus, jobs["ppo-reaching-srl-seed0"].gpus) == (1, 0)


def test_a_task_that_comes_back_is_one_agent_and_dataset_and_a_position_of_every_fit():
    """Continual World's CW20 repeats its tasks: reaching -> pushing -> reaching trains reaching's agents and
    records its dataset once; the SRL learners and the hypernetwork learn the sequence of three."""
    from vcrl.encode import config_for_scale as encode_config
    from vcrl.hyperfit import config_for_scale as hyperfit_config

    tasks = ["reaching", "pushing", "reaching"]
    sweep = parse_sweep(
        {"directory": "x", "tasks": tasks, "obs": ["numeric"], "learners": ["csrl"], "hyperfit": ["numeric"]}
    )
    jobs = sweep.jobs()
    assert sorted(j for j in jobs if jobs[j].kind in ("ppo", "record")) == [
        "ppo-pushing-numeric-seed0",
        "ppo-reaching-numeric-seed0",
        "record-pushing",
        "record-reaching",
    ]
    assert encode_config(sweep.scale).tasks == tasks and hyperfit_config(sweep.scale, "numeric", 0).tasks == tasks
    with pytest.raises(RunError, match="names an entry twice"):  # other lists still name each entry once
        parse_sweep({"directory": "x", "obs": ["numeric", "numeric"]})


def test_methods_train_one_agent_through_the_tasks_per_method_and_seed_and_only_the_final_eval_waits():
    from vcrl.continual_ppo import config_for_scale

    sweep = parse_sweep(
        {
            "directory": "x",
            "tasks": ["reaching", "pressing"],
            "seeds": 2,
            "hyperfit": ["numeric"],
            "methods": ["finetune", "packnet"],
            "distill": ["distill-replay"],
            "overrides": {"numeric_envs": 2, "numeric_steps": 1000, "numeric_snapshot_every": 500},
        }
    )
    jobs = sweep.jobs()
    assert jobs["hyperfit-numeric-distill-replay-seed0"].args == {
        "obs": "numeric",
        "seed": 0,
        "learner": "distill-replay",
    }
    assert jobs["hyperfit-numeric-distill-replay-seed0"].deps == ("eval-agents",)
    assert "hyperfit-numeric-distill-replay-seed0" in jobs["eval"].deps
    sequences = [j for j in jobs if j.startswith("sequence-")]
    assert sequences == [
        "sequence-finetune-seed0",
        "sequence-finetune-seed1",
        "sequence-packnet-seed0",
        "sequence-packnet-seed1",
    ]
    assert set(sequences) <= set(jobs["eval"].deps) and not set(sequences) & set(jobs["eval-agents"].deps)
    from vcrl.sweep import _sum_stages

    manifest = {"jobs": {j: {"status": "finished", "seconds": 2.0} for j in jobs}}
    _sum_stages(manifest, jobs)  # the timings table of the report: sequence agents on a line of their own
    assert manifest["stages"]["ppo-sequence"]["seconds"] == 8.0 and manifest["stages"]["ppo-numeric"]["seconds"] == 8.0
    config = config_for_scale(sweep.scale, "packnet", 1)
    assert (config.tasks, config.steps_per_task, config.num_envs, config.seed) == (["reaching", "pressing"], 1000, 2, 1)


def test_a_sequence_job_trains_its_agent_once(tmp_path):
    from vcrl.sweep import _run_kind

    sweep = parse_sweep(
        {
            "directory": str(tmp_path),
            "tasks": ["reaching", "pressing"],
            "methods": ["l2"],
            "overrides": {"numeric_envs": 2, "numeric_steps": 500, "numeric_snapshot_every": 500},
        }
    )
    job = sweep.jobs()["sequence-l2-seed0"]
    assert _run_kind(tmp_path, sweep.scale, [], job, "cpu") == {"resumed_from": None, "skipped": False}
    assert [step for step, _ in snapshots(tmp_path / "sequence" / "l2-numeric-seed0")] == [0, 500, 1000]
    assert _run_kind(tmp_path, sweep.scale, [], job, "cpu")["skipped"]


def test_a_sweep_file_of_an_older_vcrl_with_inputs_for_obs_makes_the_same_jobs():
    source = {"directory": "x", "obs": ["numeric", "features"], "hyperfit": ["numeric"]}
    old = {("inputs" if k == "obs" else k): v for k, v in source.items()}
    assert parse_sweep(old).jobs() == parse_sweep(source).jobs()


def test_more_hypernetwork_seeds_grow_a_swept_directory_other_numbers_do_not():
    import vcrl
    from vcrl.checkpoints import jsonable
    from vcrl.sweep import _mismatch

    def config(**overrides):
        sweep = parse_sweep({"directory": "x", "obs": ["numeric"], "hyperfit": ["numeric"], "overrides": overrides})
        return jsonable(asdict(sweep.scale))

    before = {"stage": "sweep", "vcrl_version": vcrl.__version__, "config": config()}
    assert before["config"]["hyperfit_seeds"] == 1  # the smoke scale's
    assert _mismatch(before, config(hyperfit_seeds=3), vcrl.__version__) is None
    assert (
        _mismatch(before, config(eval_episodes=3), vcrl.__version__) == "was swept with other numbers (eval_episodes)"
    )
    older = {**before, "config": {k: v for k, v in before["config"].items() if k != "ppo_log_std_init"}}
    assert _mismatch(older, config(), vcrl.__version__) is None  # a number added since, at its empty default
    assert _mismatch(older, config(ppo_log_std_init=-1.0), vcrl.__version__) == (
        "was swept with other numbers (ppo_log_std_init)"
    )


@pytest.mark.parametrize(
    "source, message",
    [
        ({"obs": ["numeric"], "seed": 3}, "unknown sweep key 'seed'"),
        ({"obs": ["pixels"]}, "unknown 'pixels'"),
        ({"obs": ["numeric", "srl"], "learners": ["csrl"]}, "obs 'srl' comes through the 'oracle' learner's encoder"),
        ({"obs": ["features", "csrl"]}, "sampled from each task's numeric agent of seed 0"),
        ({"obs": ["numeric"], "seeds": [1, 2], "learners": ["oracle"]}, "add numeric to 'obs' and seed 0"),
        ({"obs": ["numeric"], "hyperfit": ["features"]}, "hyperfit of 'features' needs 'features' agents"),
        ({"obs": ["numeric"], "inputs": ["numeric"]}, "both 'obs' and 'inputs', the old name of 'obs'"),
        ({"overrides": {"numeric_step": 10}}, "unknown override 'numeric_step'"),
        ({"overrides": {"seeds": 3}}, "override 'seeds' is part of the grid"),
        ({"overrides": {"numeric_steps": -5}}, "overrides.numeric_steps' must be an integer >= 1"),
        ({"overrides": {"hyperfit_seeds": 0}}, "overrides.hyperfit_seeds' must be an integer >= 1"),
        ({"resources": {"ppo": {"cpu": 1}}}, "resources.ppo takes cpus and gpus"),
        ({"resources": {"train": {"cpus": 1}}}, "unknown job kind 'train'"),
        ({"seeds": 0}, "'seeds' must be an integer >= 1"),
        ({"recording": "yes"}, "'recording' must be true or false"),
        ({"scale": "huge"}, "unknown scale 'huge'"),
        (
            {
                "obs": ["numeric", "features"],
                "overrides": {"vision_envs": 8, "vision_steps": 24000, "vision_snapshot_every": 5000},
            },
            "features agents cannot train (vision_steps, vision_envs, vision_snapshot_every): --snapshot-every 5000 "
            "must be "
            "a positive multiple of one rollout (2000 steps)",
        ),
        ({"overrides": {"numeric_steps": 100}}, "numeric agents cannot train"),
        ({"methods": ["finetune", "si"]}, "sweep key 'methods': unknown 'si'; choose from finetune, l2, ewc"),
        ({"obs": ["features"], "methods": ["l2"]}, "'methods' trains numeric agents"),
        ({"distill": ["distill"]}, "'distill' trains students beside each hypernetwork fit"),
        ({"hyperfit": ["numeric"], "distill": ["distil"]}, "sweep key 'distill': unknown 'distil'"),
        (
            {
                "tasks": ["reaching", "pressing", "pushing"],
                "methods": ["multitask"],
                "overrides": {"numeric_envs": 2, "numeric_steps": 1000, "numeric_snapshot_every": 500},
            },
            "multitask agents cannot train through the tasks (numeric_steps, numeric_envs): multitask spreads",
        ),
    ],
)
def test_bad_sweep_files_are_named(source, message):
    with pytest.raises(RunError, match=re.escape(message)):
        parse_sweep({"directory": "x", **source})


def test_bad_input_is_one_line_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("directory: out\nobs: [numeric\n")
    done = subprocess.run(
        VCRL + ["sweep", "--config", str(bad)], check=False, capture_output=True, text=True, cwd=tmp_path
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "is not valid YAML at line" in done.stderr
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump({"directory": str(tmp_path / "out"), **SMALL}))
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    started = time.perf_counter()
    done = subprocess.run(
        VCRL + ["sweep", "--config", str(good), "--executor", "ray", "--address", f"127.0.0.1:{port}"],
        check=False,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert f"cannot reach the Ray cluster at 127.0.0.1:{port}" in done.stderr and "ray start --head" in done.stderr
    assert time.perf_counter() - started < 60 and not (tmp_path / "out").exists()  # nothing started, nothing written
    done = subprocess.run(
        VCRL + ["sweep", "--config", str(tmp_path / "missing.yaml")], check=False, capture_output=True, text=True
    )
    assert done.returncode == 2 and "no sweep file" in done.stderr


@pytest.mark.slow
def test_a_sweep_with_srl_agents_records_and_encodes_first(tmp_path):
    """The SRL branch of the graph on the local executor: record -> encode (per learner) -> summary -> srl/csrl
    agents."""
    sweep = parse_sweep(
        {
            "directory": str(tmp_path / "run"),
            "scale": "smoke",
            "tasks": ["reaching", "pushing"],
            "obs": ["numeric", "srl", "csrl"],
            "seeds": 1,
            "learners": ["oracle", "forgetting", "csrl"],
            "overrides": {
                "vision_steps": 250,
                "vision_envs": 1,
                "vision_snapshot_every": 250,
                "vision_eval_final_only": True,
            },
        }
    )
    lines: list[str] = []
    manifest = run_sweep(sweep, "local", cpus=2, echo=lines.append)
    assert all(j["status"] == "finished" and j["attempts"] == 1 for j in manifest["jobs"].values()), manifest["jobs"]
    run = tmp_path / "run"
    for learner in ("oracle", "forgetting", "csrl"):
        assert (run / "encode" / f"{learner}-seed0" / "task-1-pushing.ckpt").is_file()
    with open(run / "encode" / "probe_errors.csv", newline="") as f:  # the summary covers every learner
        assert {r["learner"] for r in csv.DictReader(f)} == {"oracle", "forgetting", "csrl"}
    report = (run / "report.md").read_text()
    assert "continual state representation learning" in report and "| pushing | csrl | 1 |" in report
    assert (run / "run.rrd").stat().st_size > 100_000 and "## Rerun recording" in report


@pytest.mark.slow
def test_a_killed_driver_takes_its_jobs_with_it_and_the_sweep_continues(tmp_path):
    config = tmp_path / "sweep.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "directory": str(tmp_path / "run"),
                "scale": "smoke",
                "tasks": ["reaching"],
                "obs": ["numeric"],
                "seeds": 1,
                "recording": False,
                "overrides": {"numeric_steps": 20000, "eval_episodes": 1},
            }
        )
    )
    driver = subprocess.Popen(
        VCRL + ["sweep", "--config", str(config)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    marker = tmp_path / "run" / "sweep" / "jobs" / "ppo-reaching-numeric-seed0.json"
    deadline = time.time() + 300
    while time.time() < deadline and not (marker.is_file() and json.loads(marker.read_text())["status"] == "running"):
        time.sleep(0.05)
    pid = json.loads(marker.read_text())["pid"]
    driver.kill()  # SIGKILL: the driver cannot clean up
    driver.wait()
    gone = time.time() + 5  # the orphan would train on for ~20 s
    while (
        time.time() < gone
        and Path(f"/proc/{pid}").exists()
        and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
    ):
        time.sleep(0.05)
    assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2]
    done = subprocess.run(VCRL + ["sweep", "--config", str(config)], check=False, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    manifest = json.loads((tmp_path / "run" / "sweep.json").read_text())
    assert all(j["status"] == "finished" for j in manifest["jobs"].values())
    assert [s for s, _ in snapshots(tmp_path / "run" / "ppo" / "reaching-numeric-seed0")][-1] == 20000
