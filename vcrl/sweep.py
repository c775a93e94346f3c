"""Experiment sweeps: ``vcrl sweep`` expands a grid into stage jobs and runs them locally or on Ray.

A sweep file (YAML) names a base scale of ``vcrl run``, overrides of its numbers, and the grid::

    directory: runs/sweep        # where every job writes (one run directory for the whole sweep)
    scale: smoke                 # smoke | demo | paper: the base numbers (vcrl/scales.py SCALES)
    overrides: {numeric_steps: 20000, eval_episodes: 10}   # any number of the scale
    tasks: [reaching, pushing]
    obs: [numeric, features, srl, csrl]                    # what the PPO agents observe
    seeds: 5                     # PPO seeds per task and observation type: a count, or a list of seeds
    learners: [oracle, forgetting, csrl, ewc]              # SRL learners (default: those the obs need)
    methods: [finetune, l2, ewc, packnet, multitask]       # one numeric agent through the tasks per method and seed
    method_options: {l2: {coef: 1000}}                     # a method's options beside its defaults (vcrl ppo --help)
    learner_options: {si: {c: 0.1}}                        # a learner's options beside its defaults (encode --help)
    distill: [distill, distill-ewc, distill-replay, distill-joint]   # students distilled beside each hyperfit
    encode_seeds: 1
    hyperfit: [numeric, csrl]    # observation types whose agents a hypernetwork regenerates
    resources: {ppo: {cpus: 1}, encode: {cpus: 2, gpus: 1}}  # per job kind
    retries: 2                   # a failed or killed job is run again up to this often
    recording: true              # the sweep's Rerun recording (DIR/run.rrd)

Jobs and their dependencies: one PPO agent per (task, obs, seed); a dataset per task
(``record``, sampled from the task's numeric agent of seed 0); one SRL learner per (learner,
seed) over the task sequence (needs every dataset), then the probe summary; an ``srl`` agent
needs the oracle of its encoder seed, a ``csrl`` agent the CSRL learner; one ``hyperfit`` per (obs,
hypernetwork seed: the ``hyperfit_seeds`` override) needs an evaluation of every agent (it fits the best
one per task); one numeric agent per (method, seed) through the task sequence (``vcrl ppo --sequence``); the final
``eval``, the Rerun recording and ``report`` come last. Every job writes into the
one run directory the stages of ``vcrl run`` use, so ``vcrl eval`` and ``vcrl report`` read the sweep as a whole.

Executors: ``local`` runs each job in its own process (spawned; at most ``--cpus`` cores' worth
at a time); ``ray`` submits each job as a Ray task with its CPU/GPU resources, to a local Ray
instance or a cluster (``--address``; the directory must then be on a file system every node
sees, and vcrl installed on every node). The driver alone writes ``RUN/sweep.json``: the sweep,
every job's status, attempts and seconds. A job that fails or whose worker dies is run again up
to ``retries`` times and continues from what its stage kept (PPO snapshots, dataset shards,
per-task SRL checkpoints, the evaluation cache); a finished job is never run again, unless its
dependencies changed (a grown grid re-runs the evaluation and the report).
"""

from __future__ import annotations

import os
import socket
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from vcrl.checkpoints import RunError, changed_numbers, jsonable, package_versions, write_json
from vcrl.envs.task import task_names
from vcrl.learners import LEARNERS, learner_names
from vcrl.methods import METHODS, method_names
from vcrl.names import DISTILL_LEARNERS, ENCODER_OF, OBS_TYPES, unique_tasks
from vcrl.run_dir import SWEEP_MANIFEST, RunDir
from vcrl.scales import SCALES, Scale
from vcrl.stages import pipeline_stages

PPO_JOB = "ppo"  # one kind of job for both PPO stages: an agent, whatever it observes


def job_kinds() -> tuple[str, ...]:
    """The kinds of job a sweep runs: ``ppo`` (an agent of either PPO stage) and every other stage's name."""
    return (PPO_JOB,) + tuple(stage.name for stage in pipeline_stages() if not stage.name.startswith(PPO_JOB))


KEYS = (
    "directory",
    "scale",
    "overrides",
    "tasks",
    "obs",
    "seeds",
    "learners",
    "encode_seeds",
    "hyperfit",
    "methods",
    "method_options",
    "learner_options",
    "distill",
    "resources",
    "retries",
    "recording",
)
GRID_FIELDS = (
    "name",
    "description",
    "tasks",
    "seeds",
    "vision_seeds",
    "vision_obs",
    "hyperfit_obs",
    "encode_seeds",
    "learners",
    "sequence_methods",
    "distill_learners",
)
GROWABLE = GRID_FIELDS + ("hyperfit_seeds",)  # may change in a directory swept before: they add (or drop) jobs
DEFAULT_RETRIES = 2


@dataclass(frozen=True)
class Job:
    """One unit of a sweep: a kind, its arguments, the jobs it waits for and its resources."""

    id: str
    kind: str
    args: dict = field(hash=False)
    deps: tuple[str, ...] = ()
    cpus: float = 1
    gpus: float = 0

    def fingerprint(self) -> dict:
        return {"kind": self.kind, "args": self.args, "deps": sorted(self.deps)}


@dataclass
class Sweep:
    """A validated sweep: where it writes, its numbers, its grid and its jobs."""

    directory: Path
    scale: Scale
    seeds: list[int]
    obs: list[str]
    learners: list[str]
    resources: dict[str, dict]
    retries: int
    source: dict
    recording: bool = True  # the sweep's Rerun recording, DIR/run.rrd (like vcrl run's)

    def jobs(self) -> dict[str, Job]:
        """Every job of the sweep, each after the jobs it depends on."""
        jobs: dict[str, Job] = {}
        tasks, scale = unique_tasks(self.scale.tasks), self.scale  # a task met again needs no second agent or dataset

        def add(job_id, kind, args, deps=()):
            res = self.resources.get(kind, {})
            jobs[job_id] = Job(job_id, kind, args, tuple(deps), float(res.get("cpus", 1)), float(res.get("gpus", 0)))

        def ppo_id(task, obs, seed):
            return f"ppo-{task}-{obs}-seed{seed}"

        def encode_id(learner, k):
            return f"encode-{learner}-seed{k}"

        if "numeric" in self.obs:
            for task in tasks:
                for seed in self.seeds:
                    add(ppo_id(task, "numeric", seed), PPO_JOB, {"task": task, "obs": "numeric", "seed": seed})
        if self.learners:
            for task in tasks:
                add(f"record-{task}", "record", {"task": task}, [ppo_id(task, "numeric", 0)])
            for learner in self.learners:
                for k in range(scale.encode_seeds):
                    add(
                        encode_id(learner, k), "encode", {"learner": learner, "seed": k}, [f"record-{t}" for t in tasks]
                    )
            add(
                "encode-summary",
                "encode",
                {"learner": "all"},
                [encode_id(m, k) for m in self.learners for k in range(scale.encode_seeds)],
            )
        for obs in self.obs:
            if obs == "numeric":
                continue
            for task in tasks:
                for seed in self.seeds:
                    deps = [encode_id(ENCODER_OF[obs], seed % scale.encode_seeds)] if obs in ENCODER_OF else []
                    add(ppo_id(task, obs, seed), PPO_JOB, {"task": task, "obs": obs, "seed": seed}, deps)
        agents = [j for j in jobs if jobs[j].kind == PPO_JOB]
        sequences = []  # one agent through the whole task sequence per method and seed; only the final eval waits
        for method in scale.sequence_methods:
            for seed in self.seeds:
                sequences.append(f"sequence-{method}-seed{seed}")
                add(sequences[-1], PPO_JOB, {"sequence": True, "method": method, "seed": seed})
        fits = []
        if scale.hyperfit_obs:
            add("eval-agents", "eval", {"final": False}, agents)
            for obs in scale.hyperfit_obs:
                for seed in range(scale.hyperfit_seeds):  # like encode-LEARNER-seedK: one fit per job
                    fits.append(f"hyperfit-{obs}-seed{seed}")
                    add(fits[-1], "hyperfit", {"obs": obs, "seed": seed}, ["eval-agents"])
                    for learner in scale.distill_learners:  # the field's baselines beside it, on the same agents
                        fits.append(f"hyperfit-{obs}-{learner}-seed{seed}")
                        add(fits[-1], "hyperfit", {"obs": obs, "seed": seed, "learner": learner}, ["eval-agents"])
        summary = ["encode-summary"] if self.learners else []
        add(
            "eval", "eval", {"final": True}, agents + sequences + fits + summary
        )  # its SRL matrices read the probe curves
        if self.recording:
            add("rerun", "rerun", {}, ["eval"] + summary)
        add("report", "report", {}, ["eval"] + summary + (["rerun"] if self.recording else []))
        return jobs


def _fail(message: str) -> None:
    raise RunError(message)


def _names(value, key: str, allowed: tuple[str, ...], repeats: bool = False) -> list[str]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(v, str) for v in items):
        _fail(f"sweep key {key!r} must be a non-empty list of names from {', '.join(allowed)}, got {value!r}")
    unknown = [v for v in items if v not in allowed]
    if unknown:
        _fail(f"sweep key {key!r}: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(allowed)}")
    if not repeats and len(set(items)) != len(items):
        _fail(f"sweep key {key!r} names an entry twice: {items}")
    return items


def _part_options(source: dict, key: str, listing: str, listed: list[str], registry) -> dict[str, dict]:
    """The sweep's ``key`` (``method_options``, ``learner_options``): ``{part: {option: value}}`` for parts the
    sweep's ``listing`` key lists, each option checked by the part's ``registry`` (``vcrl.registry.Registry``)."""
    given = source.get(key) or {}
    if not isinstance(given, dict):
        _fail(f"sweep key {key!r} must map {listing} to their options, got {given!r}")
    out = {}
    for name, values in given.items():
        if name not in listed:
            _fail(f"sweep key {key!r} names {name!r}, which {listing!r} does not list: add it there")
        parsed = registry.parse_options(name, values, f"sweep key {key!r}:")
        out[name] = {k: parsed[k] for k in values}
    return out


def _count(value, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        _fail(f"sweep key {key!r} must be an integer >= {minimum}, got {value!r}")
    return value


def parse_sweep(source: dict, directory: str | Path | None = None) -> Sweep:
    """A Sweep from the parsed sweep file; RunError naming the first problem."""
    if not isinstance(source, dict):
        _fail("a sweep file holds a mapping of keys (directory, scale, tasks, obs, seeds, ...)")
    unknown = [k for k in source if k not in KEYS and k != "inputs"]
    if unknown:
        _fail(f"unknown sweep key {unknown[0]!r}: the keys are {', '.join(KEYS)}")
    base = source.get("scale", "smoke")
    if base not in SCALES:
        _fail(f"sweep key 'scale': unknown scale {base!r}; choose one of {', '.join(SCALES)}")
    directory = directory if directory is not None else source.get("directory")
    if not directory or not isinstance(directory, (str, Path)):
        _fail("the sweep names no 'directory' to write to: add `directory: runs/NAME` or pass --dir")

    overrides = source.get("overrides") or {}
    if not isinstance(overrides, dict):
        _fail(f"sweep key 'overrides' must map scale numbers to values, got {overrides!r}")
    numbers = {f.name: f for f in fields(Scale) if f.name not in GRID_FIELDS + ("sequence_options", "learner_options")}
    for key, value in overrides.items():
        if key in GRID_FIELDS:
            _fail(
                f"override {key!r} is part of the grid: set it with the sweep's own keys (tasks, obs, seeds, "
                "learners, encode_seeds, hyperfit)"
            )
        if key not in numbers:
            _fail(f"unknown override {key!r}: the scale's numbers are {', '.join(numbers)}")
        default = getattr(SCALES[base], key)
        if key == "ppo_log_std_init":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                _fail(f"override 'ppo_log_std_init' must be a number (a log standard deviation), got {value!r}")
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                _fail(f"override {key!r} must be true or false, got {value!r}")
        elif isinstance(default, int) or default is None:
            _count(value, f"overrides.{key}", 1)

    tasks = _names(source.get("tasks", list(SCALES[base].tasks)), "tasks", task_names(), repeats=True)  # as in CW20
    if "inputs" in source:  # the key's name before vcrl 0.2.0
        if "obs" in source:
            _fail("the sweep has both 'obs' and 'inputs', the old name of 'obs': keep 'obs'")
        source = {("obs" if k == "inputs" else k): v for k, v in source.items()}
    observed = _names(source.get("obs", ["numeric"]), "obs", OBS_TYPES)
    seeds_value = source.get("seeds", 1)
    if isinstance(seeds_value, list):
        seeds = [_count(s, "seeds", 0) for s in seeds_value]
        if not seeds or len(set(seeds)) != len(seeds):
            _fail(f"sweep key 'seeds' must list distinct seeds, got {seeds_value!r}")
    else:
        seeds = list(range(_count(seeds_value, "seeds", 1)))
    needed = [ENCODER_OF[o] for o in observed if o in ENCODER_OF]
    learners = _names(source["learners"], "learners", tuple(learner_names())) if "learners" in source else needed
    for obs in observed:
        if obs in ENCODER_OF and ENCODER_OF[obs] not in learners:
            _fail(
                f"obs {obs!r} comes through the {ENCODER_OF[obs]!r} learner's encoder, which 'learners' leaves "
                "out: add it"
            )
    if learners and ("numeric" not in observed or 0 not in seeds):
        _fail(
            "SRL learners train on recorded datasets, which are sampled from each task's numeric agent of seed 0: "
            "add numeric to 'obs' and seed 0 to 'seeds'"
        )
    encode_seeds = _count(source.get("encode_seeds", SCALES[base].encode_seeds), "encode_seeds", 1)
    fits = _names(source["hyperfit"], "hyperfit", OBS_TYPES) if source.get("hyperfit") else []
    for obs in fits:
        if obs not in observed:
            _fail(f"hyperfit of {obs!r} needs {obs!r} agents, which 'obs' leaves out: add it to obs")

    methods = _names(source["methods"], "methods", tuple(method_names())) if source.get("methods") else []
    sequence_options = _part_options(source, "method_options", "methods", methods, METHODS)
    learner_options = _part_options(source, "learner_options", "learners", learners, LEARNERS)
    distill = _names(source["distill"], "distill", DISTILL_LEARNERS) if source.get("distill") else []
    if distill and not fits:
        _fail("'distill' trains students beside each hypernetwork fit, on its agents: name their obs in 'hyperfit'")
    if methods and "numeric" not in observed:
        _fail("'methods' trains numeric agents through the tasks beside the single-task ones: add numeric to obs")

    resources = source.get("resources") or {}
    if not isinstance(resources, dict):
        _fail(f"sweep key 'resources' must map job kinds to {{cpus, gpus}}, got {resources!r}")
    for kind, res in resources.items():
        if kind not in job_kinds():
            _fail(f"resources for unknown job kind {kind!r}: the kinds are {', '.join(job_kinds())}")
        if not isinstance(res, dict) or any(k not in ("cpus", "gpus") for k in res):
            _fail(f"resources.{kind} takes cpus and gpus, got {res!r}")
        for k, v in res.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0 or (k == "cpus" and v == 0):
                _fail(f"resources.{kind}.{k} must be a number {'> 0' if k == 'cpus' else '>= 0'}, got {v!r}")
    retries = _count(source.get("retries", DEFAULT_RETRIES), "retries", 0)
    recording = source.get("recording", True)
    if not isinstance(recording, bool):
        _fail(f"sweep key 'recording' must be true or false, got {recording!r}")

    scale = replace(
        SCALES[base],
        **overrides,
        name=f"sweep ({base})",
        description=f"a sweep over {len(tasks)} task(s), {len(observed)} observation type(s) and {len(seeds)} seed(s) "
        f"on the {base} scale's numbers",
        tasks=tuple(tasks),
        seeds=len(seeds),
        vision_seeds=len(seeds),
        vision_obs=tuple(o for o in observed if o != "numeric"),
        hyperfit_obs=tuple(fits),
        encode_seeds=encode_seeds,
        learners=tuple(learners),
        sequence_methods=tuple(methods),
        sequence_options=sequence_options,
        learner_options=learner_options,
        distill_learners=tuple(distill),
    )
    from vcrl.continual_ppo import config_for_scale as sequence_config_for_scale
    from vcrl.ppo import config_for_scale as ppo_config_for_scale

    for method in methods:
        try:
            sequence_config_for_scale(scale, method, seeds[0]).validate()
        except RunError as err:
            _fail(f"the sweep's {method} agents cannot train through the tasks (numeric_steps, numeric_envs): {err}")

    for obs in observed:  # numbers PPO refuses (a snapshot interval that is no whole rollout, ...) fail here, not later
        try:
            ppo_config_for_scale(scale, tasks[0], obs, seeds[0]).validate()
        except RunError as err:
            prefix = "numeric" if obs == "numeric" else "vision"
            _fail(
                f"the sweep's {obs} agents cannot train ({prefix}_steps, {prefix}_envs, {prefix}_snapshot_every): {err}"
            )
    return Sweep(Path(directory), scale, seeds, observed, learners, resources, retries, source, recording)


def load_sweep(path: str | Path, directory: str | Path | None = None) -> Sweep:
    """Read and validate a sweep file; RunError naming the problem."""
    import yaml

    path = Path(path)
    if not path.is_file():
        _fail(f"no sweep file {path}: write one (see `vcrl sweep --help` for its keys)")
    try:
        source = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        _fail(f"{path} is not valid YAML{where}: {getattr(err, 'problem', err)}")
    return parse_sweep(source, directory)


# --- one job, in a worker process ---------------------------------------------------------
def run_job(directory: str, scale: dict, learners: list[str], job: dict, device: str, attempt: int) -> dict:
    """Run one job (in whichever process the executor gives it); returns what it did.

    Its output goes to RUN/sweep/logs/JOB.log; RUN/sweep/jobs/JOB.json says where it runs (pid,
    host, attempt) while it does.
    """
    run = Path(directory)
    scale = Scale(**{k: tuple(v) if isinstance(v, list) else v for k, v in scale.items()})
    job = Job(**{**job, "deps": tuple(job["deps"])})
    jobs_dir, logs_dir = RunDir(run).sweep_jobs, RunDir(run).sweep_logs
    jobs_dir.mkdir(parents=True, exist_ok=True)
    logs_dir.mkdir(parents=True, exist_ok=True)
    marker = jobs_dir / f"{job.id}.json"
    write_json(
        marker,
        {
            "job": job.id,
            "status": "running",
            "attempt": attempt,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
    )
    started = time.perf_counter()
    with open(logs_dir / f"{job.id}.log", "a") as log:
        log.write(f"--- attempt {attempt}, pid {os.getpid()}, {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        log.flush()
        saved = os.dup(1), os.dup(2)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            import torch

            threads = max(1, int(job.cpus))  # jobs side by side must not oversubscribe the cores
            torch.set_num_threads(threads)
            os.environ.setdefault("LP_NUM_THREADS", str(threads))  # lavapipe's render threads, read at its start
            job_device = (
                device if device != "auto" else ("cuda" if job.gpus > 0 and torch.cuda.is_available() else "cpu")
            )
            done = _run_kind(run, scale, learners, job, job_device)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
    done = {"seconds": time.perf_counter() - started, **done}
    write_json(
        marker,
        {
            "job": job.id,
            "status": "finished",
            "attempt": attempt,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            **done,
        },
    )
    return done


def _run_kind(run: Path, scale: Scale, learners: list[str], job: Job, device: str) -> dict:
    """One job: one part of a stage (an agent, a dataset, a learner, a fit) or a whole stage (the evaluation,
    the recording, the report), with the config the stage derives from the sweep's scale."""
    from vcrl.stages import StageContext

    a, ctx = job.args, StageContext(device=device, echo=lambda line: print(line, flush=True))
    if job.kind == PPO_JOB and a.get("sequence"):
        from vcrl.continual_ppo import config_for_scale, train_sequence_agent

        return train_sequence_agent(run, config_for_scale(scale, a["method"], a["seed"], device))
    if job.kind == PPO_JOB:
        from vcrl.ppo import config_for_scale, train_agent

        return train_agent(run, config_for_scale(scale, a["task"], a["obs"], a["seed"], device))
    if job.kind == "record":
        from vcrl.record import config_for_scale, record_task

        record_task(RunDir(run), config_for_scale(scale, a["task"], "", device))
    elif job.kind == "encode":
        from vcrl.encode import config_for_scale, train_encoders

        summary = a["learner"] == "all"  # the summary trains nothing: it loads every learner's finished tasks
        config = config_for_scale(
            scale, device, learners=learners if summary else [a["learner"]], seeds=None if summary else [a["seed"]]
        )  # a job given gpus trains on one
        train_encoders(run, config, progress=False, summary=summary)
    elif job.kind == "hyperfit":
        from vcrl.hyperfit import config_for_scale, fit_and_regenerate

        config = config_for_scale(scale, a["obs"], a["seed"], device)
        fit_and_regenerate(run, replace(config, learner=a.get("learner", "hypernetwork")))
    elif job.kind in ("eval", "rerun", "report"):
        stage = next(s for s in pipeline_stages() if s.name == job.kind)
        stage.run(RunDir(run), stage.config(scale, device), ctx)
    else:
        raise RunError(f"unknown job kind {job.kind!r}")
    return {}


# --- executors ----------------------------------------------------------------------------
class JobFailed(Exception):
    """A job's attempt ended without a result: its error, or how its worker died."""


def _local_worker(conn, *args) -> None:
    from vcrl.processes import die_with_parent

    die_with_parent()
    try:
        conn.send(("ok", run_job(*args)))
    except BaseException as err:  # noqa: BLE001 - every failure goes back to the driver
        conn.send(("error", f"{type(err).__name__}: {err}", traceback.format_exc()))
    finally:
        conn.close()


class LocalExecutor:
    """Each job in its own spawned process, as many at once as ``cpus`` cores allow."""

    name = "local"
    submitted = "started"

    def __init__(self, cpus: int | None = None):
        import multiprocessing

        self.cpus = cpus or os.cpu_count() or 1
        self._ctx = multiprocessing.get_context("spawn")  # SAPIEN and torch do not survive a fork
        self._running: dict[int, tuple] = {}
        self._next = 0

    def fits(self, job: Job, running: list[Job]) -> bool:
        busy = sum(min(j.cpus, self.cpus) for j in running)
        return not running or busy + min(job.cpus, self.cpus) <= self.cpus

    def submit(self, job: Job, args: tuple):
        here, there = self._ctx.Pipe(duplex=False)
        process = self._ctx.Process(target=_local_worker, args=(there, *args), name=f"vcrl-{job.id}", daemon=False)
        process.start()
        there.close()
        self._next += 1
        self._running[self._next] = (process, here)
        return self._next

    def wait(self, handles: list) -> list:
        from multiprocessing.connection import wait

        sentinels = {self._running[h][0].sentinel: h for h in handles}
        ready = wait(list(sentinels))
        return [sentinels[s] for s in ready]

    def result(self, handle) -> dict:
        from vcrl.processes import collect

        process, conn = self._running.pop(handle)
        message = collect(process, conn)
        if message is None:
            raise JobFailed(f"its worker process died (exit code {process.exitcode})")
        if message[0] == "error":
            raise JobFailed(message[1])
        return message[1]

    def shutdown(self) -> None:
        for process, _ in self._running.values():
            process.terminate()
            process.join()
        self._running.clear()


class RayExecutor:
    """Each job a Ray task with its CPU/GPU resources, on a local Ray instance or a cluster."""

    name = "ray"
    submitted = "submitted"  # Ray starts it when its resources are free

    def __init__(self, address: str | None = None, cpus: int | None = None):
        try:
            import ray
        except ImportError:
            _fail("the ray executor needs Ray: pip install 'vcrl[ray]' (or ray) into this environment")
        self.ray = ray
        if address:
            _check_reachable(address)
        try:
            ray.init(
                address=address or None,
                num_cpus=None if address else (cpus or os.cpu_count()),
                include_dashboard=False,
                log_to_driver=False,
                ignore_reinit_error=True,
                logging_level="WARNING",
                configure_logging=True,
            )
        except (ConnectionError, RuntimeError) as err:
            _fail(f"cannot connect to the Ray cluster at {address}: {str(err).splitlines()[0]}")
        self._remote = ray.remote(run_job)
        self._pending: set = set()

    def fits(self, job: Job, running: list[Job]) -> bool:
        return True  # Ray queues a task until its resources are free

    def submit(self, job: Job, args: tuple):
        ref = self._remote.options(
            num_cpus=job.cpus, num_gpus=job.gpus, max_retries=0, retry_exceptions=False, name=job.id
        ).remote(*args)
        self._pending.add(ref)
        return ref

    def wait(self, handles: list) -> list:
        ready, _ = self.ray.wait(handles, num_returns=1)
        return ready

    def result(self, handle) -> dict:
        from ray import exceptions

        self._pending.discard(handle)
        try:
            return self.ray.get(handle)
        except exceptions.RayTaskError as err:
            cause = err.cause if getattr(err, "cause", None) is not None else err
            raise JobFailed(f"{type(cause).__name__}: {str(cause).splitlines()[-1] if str(cause) else ''}") from None
        except exceptions.RayError as err:  # the worker died, the node went away, ...
            raise JobFailed(f"{type(err).__name__}: {str(err).splitlines()[0]}") from None

    def shutdown(self) -> None:
        for ref in self._pending:  # on a cluster, tasks would otherwise run on after the driver stops
            self.ray.cancel(ref, force=True)
        self._pending.clear()
        self.ray.shutdown()


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A one-line error now, not Ray's long retries, when ``address`` (HOST:PORT, ray://HOST:PORT) is unreachable."""
    if address == "auto":
        return
    host_port = address.split("://", 1)[-1]
    host, _, port = host_port.rpartition(":")
    if not host or not port.isdigit():
        _fail(f"--address {address!r} is not HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        _fail(
            f"cannot reach the Ray cluster at {address} ({err.strerror or err}): start it with `ray start --head` "
            "there, or check the address"
        )


def make_executor(name: str, address: str | None = None, cpus: int | None = None):
    if name == "local":
        if address:
            _fail("--address is for the ray executor: pass --executor ray")
        return LocalExecutor(cpus)
    if name == "ray":
        return RayExecutor(address, cpus)
    _fail(f"unknown --executor {name!r}: choose local or ray")


# --- the driver ---------------------------------------------------------------------------
SEQUENCE_STAGE = "ppo-sequence"  # the agents trained through the task sequence (no stage of vcrl run)


def _stage_name(job: Job) -> str:
    if job.kind == PPO_JOB and job.args.get("sequence"):
        return SEQUENCE_STAGE
    if job.kind == PPO_JOB:
        from vcrl.ppo import NUMERIC_STAGE, VISION_STAGE

        return (NUMERIC_STAGE if job.args["obs"] == "numeric" else VISION_STAGE).name
    return job.kind


def run_sweep(
    sweep: Sweep,
    executor: str = "local",
    address: str | None = None,
    cpus: int | None = None,
    device: str = "auto",
    force: bool = False,
    echo=print,
) -> dict:
    """Run every job of ``sweep`` not finished before; returns the sweep manifest (RUN/sweep.json)."""
    run_dir = RunDir(sweep.directory)
    with run_dir.hold(run_dir.path):
        return _run_sweep(run_dir, sweep, executor, address, cpus, device, force, echo)


def _run_sweep(run_dir: RunDir, sweep: Sweep, executor, address, cpus, device, force, echo) -> dict:
    import vcrl

    run, path = run_dir.path, run_dir.sweep_manifest
    jobs = sweep.jobs()
    config = jsonable(asdict(sweep.scale))
    manifest = run_dir.claim(
        run, "sweep", lambda m: _mismatch(m, config, vcrl.__version__), None, force, SWEEP_MANIFEST, "vcrl sweep"
    )
    pool = make_executor(executor, address, cpus)  # before anything is written: an unreachable cluster writes nothing
    if manifest is None:
        run.mkdir(parents=True, exist_ok=True)
        manifest = {
            "stage": "sweep",
            "vcrl_version": vcrl.__version__,
            "scale": sweep.scale.name,
            "config": config,
            "device": device,
            "versions": package_versions(),
            "sweep": jsonable(sweep.source),
            "jobs": {},
            "stages": {},
        }
    manifest.update(sweep=jsonable(sweep.source), executor=executor, config=config)  # a grown grid's numbers
    status = manifest["jobs"]
    for job_id, job in jobs.items():
        entry = status.get(job_id)
        if entry is None or entry.get("fingerprint") != jsonable(job.fingerprint()):
            status[job_id] = {
                "status": "pending",
                "attempts": 0,
                "seconds": 0.0,
                "fingerprint": jsonable(job.fingerprint()),
            }
        elif entry["status"] != "finished":
            entry["status"] = "pending"
    for gone in [j for j in status if j not in jobs]:
        del status[gone]
    write_json(path, manifest)

    todo = [j for j in jobs if status[j]["status"] != "finished"]
    echo(f"sweep {run}: {len(jobs)} jobs, {len(jobs) - len(todo)} finished before, {len(todo)} to run on {executor}")
    started = time.perf_counter()
    running: dict = {}  # handle -> job id
    failed: list[str] = []
    try:
        while todo or running:
            for job_id in list(todo):
                job = jobs[job_id]
                if any(status[d]["status"] in ("failed", "blocked") for d in job.deps):
                    status[job_id]["status"] = "blocked"
                    todo.remove(job_id)
                    continue
                if all(status[d]["status"] == "finished" for d in job.deps) and pool.fits(
                    job, [jobs[j] for j in running.values()]
                ):
                    entry = status[job_id]
                    entry.update(status="running", attempts=entry["attempts"] + 1)
                    running[
                        pool.submit(
                            job, (str(run), asdict(sweep.scale), sweep.learners, asdict(job), device, entry["attempts"])
                        )
                    ] = job_id
                    todo.remove(job_id)
                    echo(f"[{job_id}] {pool.submitted} (attempt {entry['attempts']})")
            write_json(path, manifest)
            if not running:
                break
            for handle in pool.wait(list(running)):
                job_id = running.pop(handle)
                entry = status[job_id]
                try:
                    done = pool.result(handle)
                except JobFailed as err:
                    entry["last_error"] = str(err)
                    if entry["attempts"] <= sweep.retries:
                        entry["status"] = "pending"
                        todo.insert(0, job_id)
                        echo(f"[{job_id}] failed ({err}): retrying from what it kept")
                    else:
                        entry["status"] = "failed"
                        failed.append(job_id)
                        echo(f"[{job_id}] failed ({err}) after {entry['attempts']} attempts")
                    continue
                entry.update(
                    status="finished",
                    seconds=entry["seconds"] + done.get("seconds", 0.0),
                    **{k: v for k, v in done.items() if k != "seconds"},
                )
                entry.pop("last_error", None)
                finished = sum(s["status"] == "finished" for s in status.values())
                echo(f"[{job_id}] finished in {done.get('seconds', 0.0):.0f} s ({finished}/{len(jobs)})")
            _sum_stages(manifest, jobs)
            write_json(path, manifest)
    except BaseException:
        pool.shutdown()
        for job_id in running.values():
            status[job_id]["status"] = "interrupted"
        write_json(path, manifest)
        raise
    pool.shutdown()
    manifest["wall_seconds"] = manifest.get("wall_seconds", 0.0) + time.perf_counter() - started
    _sum_stages(manifest, jobs)
    write_json(path, manifest)
    if failed:
        blocked = [j for j, s in status.items() if s["status"] == "blocked"]
        _fail(
            f"{len(failed)} job(s) failed after {sweep.retries + 1} attempts ({', '.join(failed)}: "
            f"{status[failed[0]]['last_error']}); {len(blocked)} job(s) wait on them. Logs: {run / 'sweep' / 'logs'}; "
            "run the sweep again to retry them"
        )
    return manifest


def _sum_stages(manifest: dict, jobs: dict[str, Job]) -> None:
    """Seconds per pipeline stage, summed over its jobs (the report's timings table)."""
    stages: dict[str, dict] = {}
    for job_id, job in jobs.items():
        entry = manifest["jobs"][job_id]
        stage = stages.setdefault(_stage_name(job), {"status": "finished", "seconds": 0.0})
        stage["seconds"] += entry["seconds"]
        if entry["status"] != "finished":
            stage["status"] = entry["status"]
    manifest["stages"] = stages


def _mismatch(manifest: dict, config: dict, version: str) -> str | None:
    if manifest.get("stage") != "sweep":
        return "was not made by `vcrl sweep`"
    if manifest.get("vcrl_version") != version:
        return f"was made by vcrl {manifest.get('vcrl_version')}, this is vcrl {version}"
    numbers = {k: v for k, v in config.items() if k not in GROWABLE}
    before = {k: v for k, v in manifest.get("config", {}).items() if k not in GROWABLE}
    changed = changed_numbers(before, numbers)
    if changed:
        return f"was swept with other numbers ({', '.join(changed)})"
    return None
