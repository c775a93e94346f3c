"""The run directory: the one rule for starting, continuing and replacing a part, the one writer per part, and
the layout rule that no stage imports another."""

from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import vcrl
from vcrl.checkpoints import RunError, write_json
from vcrl.run_dir import RunDir
from vcrl.stages import PIPELINE

HOLDER = (
    "import sys, time\n"
    "from vcrl.run_dir import RunDir\n"
    "run = RunDir(sys.argv[1])\n"
    "with run.hold(run.agent('reaching', 'numeric', 0)):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(600)\n"
)


def _agent(run: RunDir, config: dict | None = None) -> Path:
    part = run.agent("reaching", "numeric", 0)
    write_json(part / "manifest.json", {"config": config or {"steps": 10}})
    return part


def _same_steps(manifest: dict) -> str | None:
    return None if manifest["config"]["steps"] == 10 else "was trained with another configuration"


def test_a_new_part_starts_and_a_missing_one_cannot_be_resumed(tmp_path):
    run = RunDir(tmp_path)
    part = run.agent("reaching", "numeric", 0)
    assert run.claim(part, "agent", resume=False) is None and run.claim(part, "agent", resume=None) is None
    with pytest.raises(RunError, match=r"nothing to resume: .* holds no agent \(drop --resume to start one\)$"):
        run.claim(part, "agent", resume=True)


def test_a_part_that_is_there_is_continued_refused_or_replaced(tmp_path):
    run = RunDir(tmp_path)
    part = _agent(run)
    assert run.claim(part, "agent", _same_steps, resume=True) == {"config": {"steps": 10}}
    assert run.claim(part, "agent", _same_steps, resume=None) == {"config": {"steps": 10}}
    with pytest.raises(RunError, match="already holds an agent: pass --resume to continue it or --force to start over"):
        run.claim(part, "agent", _same_steps, resume=False)
    _agent(run, {"steps": 20})
    with pytest.raises(RunError, match="was trained with another configuration: use another directory, or --force"):
        run.claim(part, "agent", _same_steps, resume=None)
    assert run.claim(part, "agent", _same_steps, resume=None, force=True) is None
    assert not part.exists()


def test_a_directory_another_command_made_is_refused_and_deleted_only_with_force(tmp_path):
    run = RunDir(tmp_path)
    part = run.agent("reaching", "numeric", 0)
    part.mkdir(parents=True)
    (part / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="is not empty and was not made by `vcrl ppo`: use another directory, or --"):
        run.claim(part, "agent", made_by="vcrl ppo")
    assert (part / "notes.txt").read_text() == "mine"
    assert run.claim(part, "agent", force=True) is None and not part.exists()


def test_a_corrupt_manifest_is_named_in_one_line(tmp_path):
    run = RunDir(tmp_path)
    part = run.agent("reaching", "numeric", 0)
    part.mkdir(parents=True)
    (part / "manifest.json").write_text("{not json")
    with pytest.raises(RunError, match=r"manifest.json is corrupt .*--force"):
        run.claim(part, "agent")


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_holder_is_taken_over(tmp_path):
    run = RunDir(tmp_path / "run")
    part = run.agent("reaching", "numeric", 0)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run.path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunError, match=rf"is being written by process {holder.pid} on .*: wait for it to end"):
            with run.hold(part):
                pass
        _agent(run)
        with pytest.raises(RunError, match=rf"is being written by process {holder.pid}"):  # --force deletes nothing
            run.clear(run.path)
        assert (part / "manifest.json").is_file()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    lock = part.parent / f".{part.name}.lock"
    assert lock.is_file()  # a killed holder could not delete it
    with run.hold(part):  # but the kernel let its lock go
        with run.hold(part):  # and this process may hold it again
            assert str(holder.pid) not in lock.read_text()
    assert not lock.exists()
    run.clear(run.path)
    assert not run.path.exists()


def test_a_refused_command_leaves_no_folder_behind(tmp_path):
    run = RunDir(tmp_path / "run")
    part = run.hyperfit("numeric", 0)
    with pytest.raises(RunError, match="nothing to resume"):
        with run.hold(part):
            run.claim(part, "hypernetwork fit", resume=True)
    assert not run.path.exists()


def test_the_run_directory_lists_what_its_stages_wrote(tmp_path):
    run = RunDir(tmp_path)
    for seed in (1, 0):
        write_json(run.agent("pushing", "csrl", seed) / "manifest.json", {})
        write_json(run.hyperfit("csrl", seed, regulariser=seed == 0) / "manifest.json", {})
    (run.agent("pushing", "csrl", 0) / "snapshots").mkdir()
    for step in (500, 0):
        (run.agent("pushing", "csrl", 0) / "snapshots" / f"step_{step:09d}.zip").write_bytes(b"")
    assert [p.name for p in run.agents()] == ["pushing-csrl-seed0", "pushing-csrl-seed1"]
    assert [p.name for p in run.hyperfits()] == ["csrl-noreg-seed1", "csrl-seed0"]
    assert run.final_snapshot("pushing", "csrl", 0).name == "step_000000500.zip"
    with pytest.raises(RunError, match="has no snapshot: train it with `vcrl ppo --task pushing --obs csrl --seed 1"):
        run.final_snapshot("pushing", "csrl", 1)
    assert json.loads((run.agent("pushing", "csrl", 1) / "manifest.json").read_text()) == {}


# --- the layout: stages side by side over shared parts --------------------------------------------------------
PACKAGE = Path(vcrl.__file__).parent
STAGE_MODULES = {entry.partition(":")[0] for entry in PIPELINE}
ORCHESTRATORS = {"vcrl.cli", "vcrl.pipeline", "vcrl.sweep", "vcrl.dry_run"}  # they run the stages; nothing imports them


def _imports(path: Path) -> set[str]:
    """Every vcrl module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vcrl"):
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}  # `from vcrl import ppo`
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("vcrl")}
    return found


def _modules() -> dict[str, Path]:
    return {
        ".".join(("vcrl",) + p.relative_to(PACKAGE).with_suffix("").parts).removesuffix(".__init__"): p
        for p in PACKAGE.rglob("*.py")
    }


def test_no_stage_imports_another_stage_and_no_shared_part_imports_a_stage():
    assert STAGE_MODULES == {
        "vcrl.ppo",
        "vcrl.record",
        "vcrl.encode",
        "vcrl.hyperfit",
        "vcrl.evaluate",
        "vcrl.run_recording",
        "vcrl.report",
    }
    wrong = {}
    for name, path in _modules().items():
        if name in ORCHESTRATORS:
            continue
        stages = (_imports(path) & STAGE_MODULES) - {name}
        if stages:
            wrong[name] = sorted(stages)
    assert wrong == {}, "stage modules imported below the orchestrators"
    for name, path in _modules().items():
        assert not (_imports(path) & ORCHESTRATORS) or name in ORCHESTRATORS, f"{name} imports an orchestrator"


def test_scoring_imports_no_training_code():
    """Scoring loads agents through the agents on disk (vcrl.agents), not through the code that trains them."""
    training = STAGE_MODULES | {"vcrl.continual_ppo", "vcrl.distill"}
    for name, path in _modules().items():
        if name.startswith("vcrl.scoring") or name == "vcrl.cl_metrics":
            assert not (_imports(path) & training), f"{name} imports {sorted(_imports(path) & training)}"


def test_no_method_or_learner_name_is_tested_outside_its_own_file():
    """What a continual-RL method or an SRL learner does is in its file (vcrl/methods/, vcrl/learners/): no other
    module compares a name with one of theirs (``method == "packnet"``, ``name in ("ewc", "si")``). CSRL's name is
    also an observation type's, which the stages may test."""
    from vcrl.learners import learner_names
    from vcrl.methods import method_names
    from vcrl.names import OBS_TYPES

    names = (set(method_names()) | set(learner_names())) - set(OBS_TYPES)
    found = []
    for name, path in _modules().items():
        if name.startswith(("vcrl.methods", "vcrl.learners")):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                operands = [node.left, *node.comparators]
                constants = [
                    c for o in operands for c in ([o] if isinstance(o, ast.Constant) else getattr(o, "elts", []))
                ]
                hits = {c.value for c in constants if isinstance(c, ast.Constant) and c.value in names}
                found += [f"{name}:{node.lineno} {sorted(hits)}"] if hits else []
    assert found == []


def test_every_stage_follows_the_protocol():
    from vcrl.scales import SCALES
    from vcrl.stages import NEW, pipeline_stages

    stages = pipeline_stages()
    assert [s.name for s in stages] == [
        "ppo-numeric",
        "record",
        "encode",
        "ppo-vision",
        "hyperfit",
        "eval",
        "rerun",
        "report",
    ]
    empty = RunDir("/nonexistent/run")
    for stage in stages:
        config = stage.config(SCALES["demo"], "cpu")
        assert stage.status(empty, config) == NEW, stage.name
        assert stage.estimate(config, SCALES["demo"], gpu=False).seconds > 0, stage.name
