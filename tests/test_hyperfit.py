"""`vcrl hyperfit` and its part of `vcrl eval`: regenerated agents match, the regulariser prevents drift,
resume, bad input, the comparison figure and ratio tables.

Agents are tiny PPO runs (one rollout of 4 instances); hypernetworks have 16-wide hidden layers
(the study's 256 is checked by size) but the default schedule: 20 epochs of 25 full-batch steps per task.
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from tests.conftest import WideEnv
from vcrl.checkpoints import RunError
from vcrl.hyperfit import TIMING_KEYS, HyperfitConfig, agent_weights, fit_hypernetwork, regenerate
from vcrl.models.agent_hypernet import AgentHyperNet, weight_match
from vcrl.models.policy import StudyActorCritic
from vcrl.ppo import PPOConfig, train_ppo
from vcrl.processes import torch_threads
from vcrl.run_dir import AFTER_TASK, HYPERNET_CHECKPOINT, LOSSES, RunDir, snapshots
from vcrl.scoring import EvalConfig, evaluate_run, evaluate_snapshot
from vcrl.scoring.cache import digest

SMALL = {"hidden": (16, 16)}
EPISODES = 4
# tolerances of "regenerated = original": measured ~1e-7 relative, ~1e-6 absolute (float32 round-off)
RELATIVE_TOLERANCE, ABSOLUTE_TOLERANCE, ACTION_TOLERANCE = 1e-4, 1e-3, 1e-4
AGENTS = [("reaching", 0), ("reaching", 1), ("pushing", 2)]  # pushing's own seed: a different initialisation


def _train(run):
    for task, seed in AGENTS:
        train_ppo(
            run,
            PPOConfig(task=task, steps=1_000, num_envs=4, snapshot_every=1_000, seed=seed, device="cpu"),
            progress=False,
        )


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A run with agents, their evaluation, and a regularised and an unregularised fit, both regenerated."""
    run = tmp_path_factory.mktemp("run")
    _train(run)
    evaluate_run(run, EvalConfig(episodes=EPISODES), progress=False)
    started = time.perf_counter()
    with torch_threads(1):  # the thread count decides the last bits: the resumed fit's test runs it on one too
        fit_hypernetwork(run, HyperfitConfig(**SMALL), progress=False)
        print(f"one small fit (2 tasks x 500 steps): {time.perf_counter() - started:.1f} s")
        fit_hypernetwork(run, HyperfitConfig(**SMALL, regulariser=False), progress=False)
    regenerate(run, "numeric", 0)
    regenerate(run, "numeric", 0, regulariser=False)
    return run


def _weights_of(directory):
    return agent_weights(snapshots(directory)[-1][1])


def test_default_hypernetwork_has_the_study_size():
    for width, outputs in ((32, 115_719), (1024, 369_671), (128, 140_295)):
        policy = StudyActorCritic(
            gym.spaces.Box(-1, 1, (width,), np.float32), gym.spaces.Box(-1, 1, (3,), np.float32), lambda _: 1e-3
        )
        shapes = [(name, list(p.shape)) for name, p in policy.named_parameters()]
        with torch.device("meta"):  # sizes without allocating the 95 M parameters
            module = AgentHyperNet(shapes, ["reaching", "pushing"])
        assert module.hnet.num_outputs == outputs
        hidden = 32 * 256 + 256 + 256 * 256 + 256  # 32 -> 256 -> 256 (thesis Table 4.6)
        assert sum(p.numel() for p in module.hnet.net.parameters()) == hidden + 257 * outputs
        assert [tuple(e.shape) for e in module.hnet.embeddings] == [(32,), (32,)]
    assert hidden + 257 * 369_671 == 95_079_687  # the ~95 M of the features agent
    module = AgentHyperNet([(name, list(p.shape)) for name, p in policy.named_parameters()], ["reaching"])
    policy.load_state_dict(module.generate("reaching"))  # every tensor of the real network, strictly


def test_targets_are_the_best_agents_and_only_the_hypernetwork_is_stored(fitted):
    run = fitted
    rows = json.loads((run / "eval" / "ppo" / "ppo_eval.json").read_text())["snapshots"]
    reaching = min((r for r in rows if r["task"] == "reaching"), key=lambda r: (r["mean_distance_m"], r["seed"]))
    manifest = json.loads((RunDir(run).hyperfit("numeric", 0) / "manifest.json").read_text())
    targets = {t["task"]: t for t in manifest["targets"]}
    assert targets["reaching"]["seed"] == reaching["seed"] and targets["pushing"]["seed"] == 2
    assert (
        targets["reaching"]["snapshot"]
        == f"ppo/reaching-numeric-seed{reaching['seed']}/snapshots/step_{reaching['step']:09d}.zip"
    )
    assert manifest["status"] == "finished" and manifest["config"]["hidden"] == [16, 16]
    ckpt = torch.load(RunDir(run).hyperfit("numeric", 0) / HYPERNET_CHECKPOINT, weights_only=False)
    assert all(key.startswith("hnet.") for key in ckpt["state_dict"]) and "optimizer_states" not in ckpt
    assert sum(v.numel() for v in ckpt["state_dict"].values()) == manifest["num_parameters"]
    with open(RunDir(run).hyperfit("numeric", 0) / LOSSES) as f:
        losses = list(csv.DictReader(f))
    assert len(losses) == 2 * 20 * 25 and {"task_loss", "regulariser", "lr"} <= set(losses[0])
    assert float(losses[-1]["lr"]) == pytest.approx(3e-3 * 0.25**3)  # step decay 5 epochs x 0.25
    assert float(losses[0]["regulariser"]) == 0 and float(losses[-1]["regulariser"]) >= 0
    again = AgentHyperNet.load_from_checkpoint(
        RunDir(run).hyperfit("numeric", 0) / HYPERNET_CHECKPOINT, map_location="cpu"
    )
    assert again.tasks == ["reaching", "pushing"] and again.tasks_done == 2


def test_the_target_is_the_best_snapshot_over_the_whole_training_and_every_seed(fitted, tmp_path):
    """Thesis 5.3: the agent that "performed best over the whole training and over all five seeds" - here an
    earlier snapshot of seed 1 beats both seeds' final ones; a tie goes to the lower seed, then the earlier step."""
    import shutil

    from vcrl.hyperfit import best_agents

    shutil.copytree(fitted / "ppo", tmp_path / "ppo")

    def scored(distances):
        rows = [
            {"agent": f"{task}-numeric-seed{seed}", "task": task, "obs": "numeric", "seed": seed, "step": step}
            | {"mean_distance_m": d, "success_rate": 0.0, "mean_return": 0.0}
            for (task, seed, step), d in distances.items()
        ]
        eval_path = tmp_path / "eval" / "ppo" / "ppo_eval.json"
        eval_path.parent.mkdir(parents=True, exist_ok=True)
        eval_path.write_text(json.dumps({"snapshots": rows}))
        return {t.task: (t.seed, t.step, t.mean_distance_m) for t in best_agents(tmp_path, "numeric", ["reaching"])}

    distances = {
        ("reaching", 0, 0): 0.9,
        ("reaching", 0, 1_000): 0.5,
        ("reaching", 1, 0): 0.3,
        ("reaching", 1, 1_000): 0.6,
        ("pushing", 2, 0): 0.2,
        ("pushing", 2, 1_000): 0.4,
    }
    assert scored(distances) == {"reaching": (1, 0, 0.3)}  # not seed 0's final 0.5, the best final one
    assert scored(distances | {("reaching", 0, 1_000): 0.3}) == {"reaching": (0, 1_000, 0.3)}  # the lower seed
    assert scored(distances | {("reaching", 1, 1_000): 0.3}) == {"reaching": (1, 0, 0.3)}  # then the earlier step
    del distances[("reaching", 1, 1_000)]
    with pytest.raises(RunError, match="no score for the last snapshot of reaching-numeric-seed1.*vcrl eval"):
        scored(distances)


def test_regenerated_agents_match_their_originals_and_act_alike(fitted):
    run = fitted
    manifest = json.loads((RunDir(run).hyperfit("numeric", 0) / "manifest.json").read_text())
    observations = np.random.default_rng(0).uniform(-1, 1, (512, 32)).astype(np.float32)
    for target in manifest["targets"]:
        regenerated = RunDir(run).hyperfit("numeric", 0) / "agents" / target["task"]
        original_zip = run / target["snapshot"]
        match = weight_match(_weights_of(regenerated), agent_weights(original_zip))
        print(f"{target['task']}: relative error {match['relative_error']:.2e}, largest {match['max_abs_error']:.2e}")
        assert match["relative_error"] < RELATIVE_TOLERANCE and match["max_abs_error"] < ABSOLUTE_TOLERANCE
        mine = json.loads((regenerated / "manifest.json").read_text())
        assert (
            mine["config"]
            == json.loads((RunDir(run).agent(target["task"], "numeric", target["seed"]) / "manifest.json").read_text())[
                "config"
            ]
        )
        assert (
            mine["regenerated"]["source_snapshot"] == target["snapshot"] and mine["regenerated"]["regulariser"] is True
        )
        a = PPO.load(snapshots(regenerated)[-1][1], device="cpu").predict(observations, deterministic=True)[0]
        b = PPO.load(original_zip, device="cpu").predict(observations, deterministic=True)[0]
        assert np.abs(a - b).max() < ACTION_TOLERANCE


def test_regulariser_keeps_reaching_while_the_unregularised_fit_drifts(fitted):
    run = fitted
    manifest = json.loads((RunDir(run).hyperfit("numeric", 0) / "manifest.json").read_text())
    original = agent_weights(run / manifest["targets"][0]["snapshot"])
    drift = {
        reg: weight_match(_weights_of(RunDir(run).hyperfit("numeric", 0, reg) / "agents" / "reaching"), original)[
            "relative_error"
        ]
        for reg in (True, False)
    }
    ratio = drift[True] / drift[False]
    print(
        f"reaching weights after fitting pushing: regularised {drift[True]:.2e}, unregularised {drift[False]:.2e}, "
        f"ratio {ratio:.1e}"
    )
    assert ratio < 0.3 and drift[False] > 0.1
    pushing = json.loads((RunDir(run).hyperfit("numeric", 0, False) / "manifest.json").read_text())["match"][-1]
    assert (
        pushing["task"] == "pushing" and pushing["relative_error"] < RELATIVE_TOLERANCE
    )  # the new task is learnt either way


def test_bad_input_is_named_in_one_line(fitted, tmp_path):
    run = fitted
    with pytest.raises(RunError, match="no PPO agent for task reaching with --obs features"):
        fit_hypernetwork(run, HyperfitConfig(obs="features", **SMALL), progress=False)
    with pytest.raises(RunError, match="unknown task 'stacking'"):
        fit_hypernetwork(run, HyperfitConfig(tasks=["reaching", "stacking"], **SMALL), progress=False)
    with pytest.raises(RunError, match="another configuration"):
        fit_hypernetwork(run, HyperfitConfig(hidden=(8, 8)), progress=False)
    with pytest.raises(RunError, match="no hypernetwork fit for --obs numeric --seed 3.*fit one with `vcrl hyperfit"):
        regenerate(run, "numeric", 3)

    copy = tmp_path / "run"
    shutil.copytree(run / "ppo", copy / "ppo")
    with pytest.raises(RunError, match=f"{copy} has no evaluation .*run `vcrl eval --run {copy}` first"):
        fit_hypernetwork(copy, HyperfitConfig(**SMALL), progress=False)
    shutil.copytree(run / "eval" / "ppo", copy / "eval" / "ppo")
    pushing = RunDir(copy).agent("pushing", "numeric", 2)
    wide = PPO(StudyActorCritic, WideEnv(), n_steps=8, batch_size=8, device="cpu")
    for _, path in snapshots(pushing):  # whichever snapshot is the best one
        wide.save(path)
    with pytest.raises(
        RunError, match="has observation width 40, but the numeric agent of reaching has width 32: .*must share shapes"
    ):
        fit_hypernetwork(copy, HyperfitConfig(**SMALL), progress=False)
    shutil.copy(snapshots(pushing)[-1][1], pushing / "snapshots" / "step_000002000.zip")
    with pytest.raises(RunError, match="no score for the last snapshot of pushing-numeric-seed2: run `vcrl eval"):
        fit_hypernetwork(copy, HyperfitConfig(**SMALL), progress=False)
    assert not (copy / "hyperfit").exists()


def test_killed_fit_resumes_at_its_task_with_the_same_results(fitted, tmp_path, monkeypatch, capsys):
    from vcrl import cli

    run = fitted
    shutil.copytree(run / "ppo", tmp_path / "ppo")
    shutil.copytree(run / "eval" / "ppo", tmp_path / "eval" / "ppo")
    args = [sys.executable, "-m", "vcrl.cli", "hyperfit", "--run", str(tmp_path), "--hidden", "16,16", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")  # the reference fit ran on one thread (the fixture sets it)
    directory = RunDir(tmp_path).hyperfit("numeric", 0)
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 240
    while time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        if (directory / "manifest.json").is_file() and json.loads((directory / "manifest.json").read_text())[
            "tasks_done"
        ] == 1:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["status"] == "running" and manifest["tasks_done"] == 1  # killed inside pushing
    monkeypatch.setattr(sys, "argv", ["vcrl", *args[3:], "--regenerate"])  # refused before anything loads
    with pytest.raises(SystemExit) as refused:
        cli.run(hard_exit=False)
    err = capsys.readouterr().err
    assert refused.value.code == 2 and err.strip().count("\n") == 0
    assert err.startswith("error: ") and "is not finished (1 of 2 tasks)" in err

    done = subprocess.run(args, check=False, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert "reaching: regenerates reaching-numeric-seed" in done.stdout
    reference = RunDir(run).hyperfit("numeric", 0)
    assert (directory / LOSSES).read_text() == (reference / LOSSES).read_text()
    mine, theirs = (json.loads((d / "manifest.json").read_text()) for d in (directory, reference))
    assert set(mine["timings"]) == set(TIMING_KEYS) and set(mine["timings"]["fit_seconds"]) == {"reaching", "pushing"}
    assert {k: v for k, v in mine.items() if k != "timings"} == {k: v for k, v in theirs.items() if k != "timings"}
    a, b = (torch.load(d / HYPERNET_CHECKPOINT, weights_only=False)["state_dict"] for d in (directory, reference))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert sorted(p.name for p in directory.iterdir()) == sorted(
        [AFTER_TASK, HYPERNET_CHECKPOINT, LOSSES, "manifest.json"]
    )


def test_eval_scores_regenerated_agents_beside_the_baselines(fitted):
    run = fitted
    report = evaluate_run(run, EvalConfig(episodes=EPISODES), progress=False)
    out = run / "eval"
    assert (out / "comparison.png").stat().st_size > 10_000
    assert (out / "ppo" / "learning_curves.png").is_file() and (out / "ppo" / "table.md").is_file()  # as before
    hyper = {(r["task"], r["kind"]): r for r in report["hypernetwork"]}
    assert set(hyper) == {(t, k) for t in ("reaching", "pushing") for k in ("hypernetwork", "hypernetwork-noreg")}
    directory = RunDir(run).hyperfit("numeric", 0) / "agents" / "reaching"
    config = json.loads((directory / "manifest.json").read_text())["config"]
    direct = evaluate_snapshot(run, config, snapshots(directory)[-1][1], EPISODES)
    assert hyper[("reaching", "hypernetwork")]["mean_distance_m"] == direct.mean_distance_m
    # the regenerated agent acts like its source, so it scores like it
    source = json.loads((RunDir(run).hyperfit("numeric", 0) / "manifest.json").read_text())["targets"][0]
    assert direct.mean_distance_m == pytest.approx(source["mean_distance_m"], abs=1e-3)

    final = {r["task"]: r for r in report["final"]}
    ratios = report["ratios"]["reaching"]
    assert ratios["agents"] == ["numeric", "numeric hypernetwork", "numeric hypernetwork-noreg"]
    baseline, hypernet = final["reaching"]["mean_distance_m"], hyper[("reaching", "hypernetwork")]["mean_distance_m"]
    assert ratios["matrix"][0][1] == pytest.approx(hypernet / baseline) and ratios["matrix"][1][0] == pytest.approx(
        baseline / hypernet
    )
    assert np.allclose(np.diag(ratios["matrix"]), 1.0)
    with open(out / "ratios_reaching.csv") as f:
        rows = {r["agent"]: r for r in csv.DictReader(f)}
    assert float(rows["numeric"]["ratio_vs_numeric_hypernetwork"]) == pytest.approx(hypernet / baseline)
    assert float(rows["numeric"]["mean_distance_m"]) == pytest.approx(baseline) and rows["numeric"]["seeds"] == "2"
    markdown = (out / "ratios.md").read_text()
    assert "## reaching" in markdown and "## pushing" in markdown
    assert (
        f"| numeric | 2 | {baseline:.3f} ± {final['reaching']['std_distance_m']:.3f} | 100.0% | "
        f"{100 * hypernet / baseline:.1f}% |" in markdown
    )
    kinds = {(g["task"], g["kind"]) for g in report["comparison"]}
    assert ("pushing", "baseline") in kinds and ("pushing", "hypernetwork") in kinds
    assert json.loads((out / "ppo" / "ppo_eval.json").read_text())["ratios"] == report["ratios"]
    with open(out / "hyperfit_eval.csv") as f:
        assert len(list(csv.DictReader(f))) == 4


def test_eval_scores_every_fits_agents_after_each_task_into_continual_learning_matrices(fitted):
    """The fit keeps what it generates after each task; eval scores those agents into K x K matrices."""
    from vcrl.agents import after_task_weights
    from vcrl.report import _cl_metrics_section

    run = fitted
    rows = after_task_weights(RunDir(run).hyperfit("numeric", 0))
    assert [(k, tasks, len(w)) for k, tasks, w in rows] == [(0, ["reaching"], 1), (1, ["reaching", "pushing"], 2)]
    final = fit_hypernetwork(run, HyperfitConfig(**SMALL), progress=False)  # finished: loaded, not refitted
    generated = AgentHyperNet.load_from_checkpoint(final / HYPERNET_CHECKPOINT, map_location="cpu").generate(1)
    assert all(torch.equal(generated[name], rows[1][2][1][name]) for name in generated)  # the last row: the final fit

    report = evaluate_run(run, EvalConfig(episodes=EPISODES), progress=False)
    metrics = json.loads((run / "eval" / "cl_metrics.json").read_text())["hypernetwork"]
    assert set(metrics) == {"success", "distance"} and set(metrics["distance"]) == {"numeric", "numeric-noreg"}
    distance = metrics["distance"]["numeric"]
    assert distance["matrix"][0][1] is None and distance["seeds"] == 1  # pushing's agent before pushing: not scored
    regenerated = {r["task"]: r for r in report["hypernetwork"] if r["kind"] == "hypernetwork"}
    assert distance["matrix"][1] == pytest.approx([regenerated[t]["mean_distance_m"] for t in ("reaching", "pushing")])
    targets = json.loads((RunDir(run).hyperfit("numeric", 0) / "manifest.json").read_text())["targets"]
    assert distance["reference"] == pytest.approx([t["mean_distance_m"] for t in targets])  # the source agents
    assert distance["forgetting"][0] == pytest.approx(distance["matrix"][1][0] - distance["matrix"][0][0])
    for name in ("cl_hyperfit_success.png", "cl_hyperfit_distance.png", "cl_hyperfit_numeric-noreg_distance.csv"):
        assert (run / "eval" / name).is_file(), name
    assert "Agent hypernetworks over reaching → pushing" in "\n".join(_cl_metrics_section(run))


def test_a_fit_on_two_processes_matches_the_single_device_fit(fitted, tmp_path):
    """Under DDP (ddp_spawn, started from this process) both ranks regress the same agents, so DDP
    averages identical gradients: the fit is the single-device one, up to round-off (measured: equal)."""
    run = fitted
    short = HyperfitConfig(**SMALL, epochs=2, steps_per_epoch=10)
    for copy in ("single", "ddp"):
        shutil.copytree(run / "ppo", tmp_path / copy / "ppo")
        shutil.copytree(run / "eval" / "ppo", tmp_path / copy / "eval" / "ppo")
    reference = fit_hypernetwork(tmp_path / "single", short, progress=False)
    started = time.perf_counter()
    directory = fit_hypernetwork(
        tmp_path / "ddp", short, progress=False, devices=2, strategy="ddp_spawn", accelerator="cpu"
    )
    print(f"2 tasks x 20 steps on 2 CPU processes (ddp_spawn): {time.perf_counter() - started:.0f} s")
    assert sorted(p.name for p in directory.iterdir()) == sorted(
        [AFTER_TASK, HYPERNET_CHECKPOINT, LOSSES, "manifest.json"]
    )
    assert sorted(p.name for p in (directory / AFTER_TASK).iterdir()) == ["0.pt", "1.pt"]  # one writer, no temporaries
    mine, theirs = (json.loads((d / "manifest.json").read_text()) for d in (directory, reference))
    assert mine["status"] == "finished" and mine["devices"] == 2 and theirs["devices"] == 1
    a, b = (torch.load(d / HYPERNET_CHECKPOINT, weights_only=False)["state_dict"] for d in (directory, reference))
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-5, atol=1e-6)
    with open(directory / LOSSES) as f, open(reference / LOSSES) as g:
        rows, reference_rows = list(csv.DictReader(f)), list(csv.DictReader(g))
    assert len(rows) == len(reference_rows) == 2 * 20
    assert [float(r["loss"]) for r in rows] == pytest.approx([float(r["loss"]) for r in reference_rows], rel=1e-5)


# --- hypernetwork seeds (thesis Figure 5.3: mean and one std "over 5 training seeds") ---
def _regenerated_row(seed: int, kind: str, distance_m: float, success: float) -> dict:
    return {
        "fit": f"numeric-{'' if kind == 'hypernetwork' else 'noreg-'}seed{seed}",
        "task": "reaching",
        "obs": "numeric",
        "hyperfit_seed": seed,
        "kind": kind,
        "source_agent": "reaching-numeric-seed1",
        "step": 1_000,
        "weight_relative_error": 1e-7,
        "mean_distance_m": distance_m,
        "success_rate": success,
        "mean_return": -10.0,
    }


def test_comparison_is_mean_and_std_over_the_hypernetwork_seeds(tmp_path):
    """Known per-seed scores in, their mean and (population, as for the PPO seeds) std out: in the
    report, comparison.csv/.md, the ratio tables and the bars of the figure."""
    from vcrl.plots import comparison_bars
    from vcrl.scoring.tables import comparison, comparison_table, write_comparison

    report = {
        "episodes": 4,
        "random": {"reaching": {"mean_distance_m": 1.0, "success_rate": 0.0, "mean_return": -50.0}},
        "final": [
            {
                "task": "reaching",
                "obs": "numeric",
                "seeds": 2,
                "mean_distance_m": 0.25,
                "std_distance_m": 0.05,
                "success_rate": 0.5,
            }
        ],
    }
    regenerated = [
        _regenerated_row(1, "hypernetwork", 0.3, 0.0),
        _regenerated_row(0, "hypernetwork", 0.1, 1.0),
        _regenerated_row(0, "hypernetwork-noreg", 0.9, 0.0),
    ]
    report |= comparison(report, regenerated)
    groups = {g["kind"]: g for g in report["comparison"]}
    hyper = groups["hypernetwork"]
    assert (hyper["seeds"], hyper["hyperfit_seeds"]) == (2, [0, 1])
    assert hyper["mean_distance_m"] == pytest.approx(0.2) and hyper["std_distance_m"] == pytest.approx(0.1)
    assert hyper["success_rate"] == pytest.approx(0.5)
    assert (groups["hypernetwork-noreg"]["seeds"], groups["hypernetwork-noreg"]["std_distance_m"]) == (1, 0.0)
    assert groups["baseline"]["hyperfit_seeds"] == [] and groups["baseline"]["std_distance_m"] == 0.05
    ratios = report["ratios"]["reaching"]
    assert ratios["seeds"] == [2, 2, 1] and ratios["std_distance_m"] == pytest.approx([0.05, 0.1, 0.0])
    assert ratios["matrix"][0][1] == pytest.approx(0.2 / 0.25)

    write_comparison(tmp_path, report)
    with open(tmp_path / "comparison.csv", newline="") as f:
        rows = {r["kind"]: r for r in csv.DictReader(f)}
    assert (rows["hypernetwork"]["seeds"], rows["hypernetwork"]["hyperfit_seeds"]) == ("2", "0 1")
    assert float(rows["hypernetwork"]["mean_distance_m"]) == pytest.approx(0.2)
    assert float(rows["hypernetwork"]["std_distance_m"]) == pytest.approx(0.1)
    assert float(rows["baseline"]["random_mean_distance_m"]) == 1.0
    table = (tmp_path / "comparison.md").read_text()
    assert table == comparison_table(report) + "\n"
    assert "| reaching | numeric | 0.250 ± 0.050 (2) | 0.200 ± 0.100 (2) | 0.900 ± 0.000 (1) | 1.000 |" in table
    assert "| numeric hypernetwork | 2 | 0.200 ± 0.100 |" in (tmp_path / "ratios.md").read_text()
    with open(tmp_path / "ratios_reaching.csv", newline="") as f:
        row = next(r for r in csv.DictReader(f) if r["agent"] == "numeric hypernetwork")
    assert row["seeds"] == "2" and float(row["std_distance_m"]) == pytest.approx(0.1)

    bars = {b["kind"]: b for b in comparison_bars(report, tmp_path / "figure.png")}
    assert bars["hypernetwork"]["std_distance_m"] == pytest.approx(0.1) and bars["hypernetwork"]["seeds"] == 2
    assert bars["hypernetwork"]["mean_distance_m"] == pytest.approx(0.2) and bars["random"]["mean_distance_m"] == 1.0
    assert set(bars) == {"baseline", "hypernetwork", "hypernetwork-noreg", "random"}


def test_the_hyperfit_stage_fits_and_regenerates_every_seed(fitted, tmp_path, monkeypatch):
    """A scale with hyperfit_seeds = 2: two fits of one input with other initialisations, two sets of
    regenerated agents side by side on disk, each scored (its own cache entry), and the comparison over both."""
    import functools

    import vcrl.hyperfit
    from vcrl.hyperfit import STAGE
    from vcrl.scales import SCALES, Scale
    from vcrl.stages import StageContext

    assert [SCALES[s].hyperfit_seeds for s in ("smoke", "demo", "paper")] == [1, 1, 5] and Scale(
        "x", "y"
    ).hyperfit_seeds == 5
    run = tmp_path / "run"
    shutil.copytree(fitted / "ppo", run / "ppo")
    shutil.copytree(fitted / "eval" / "ppo", run / "eval" / "ppo")
    monkeypatch.setattr(
        vcrl.hyperfit, "HyperfitConfig", functools.partial(HyperfitConfig, **SMALL)
    )  # the stage's, small
    scale = Scale(
        "test",
        "two hypernetwork seeds",
        hyperfit_obs=("numeric",),
        hyperfit_epochs=1,
        hyperfit_seeds=2,
        eval_episodes=EPISODES,
    )
    STAGE.run(RunDir(run), STAGE.config(scale, "cpu"), StageContext("cpu"))

    fits = [RunDir(run).hyperfit("numeric", seed) for seed in (0, 1)]
    manifests = [json.loads((d / "manifest.json").read_text()) for d in fits]
    assert [m["config"]["seed"] for m in manifests] == [0, 1] and all(m["status"] == "finished" for m in manifests)
    assert manifests[0]["targets"] == manifests[1]["targets"]  # the same source agents, other hypernetworks
    a, b = (torch.load(d / HYPERNET_CHECKPOINT, weights_only=False)["state_dict"] for d in fits)
    assert a.keys() == b.keys() and not all(torch.equal(a[k], b[k]) for k in a)
    for task in ("reaching", "pushing"):
        agents = [d / "agents" / task for d in fits]
        assert [json.loads((p / "manifest.json").read_text())["regenerated"]["hyperfit_seed"] for p in agents] == [0, 1]
        assert _weights_of(agents[0]).keys() == _weights_of(agents[1]).keys()
        assert snapshots(agents[0])[-1][1] != snapshots(agents[1])[-1][1]

    report = evaluate_run(run, EvalConfig(episodes=EPISODES), progress=False)
    scored = {(r["task"], r["hyperfit_seed"]): r for r in report["hypernetwork"]}
    assert set(scored) == {(t, s) for t in ("reaching", "pushing") for s in (0, 1)}
    assert {r["fit"] for r in report["hypernetwork"]} == {"numeric-seed0", "numeric-seed1"}
    cache = json.loads((run / "eval" / "ppo" / "cache.json").read_text())

    def of_this_run(key):  # the copied cache also holds the scores of the source run's own fit, by their content
        path, size, content = key.split("|")[:3]
        return (run / path).stat().st_size == int(size) and digest(run / path) == content

    fitted_keys = [key for key in cache if key.startswith("hyperfit/numeric-seed") and of_this_run(key)]
    assert sum("/agents/" in key for key in fitted_keys) == 4  # one per regenerated agent
    assert sum("/after_task/" in key for key in fitted_keys) == 6  # per fit: reaching after 0; both after 1
    for task in ("reaching", "pushing"):
        group = next(g for g in report["comparison"] if g["task"] == task and g["kind"] == "hypernetwork")
        d = np.array([scored[(task, s)]["mean_distance_m"] for s in (0, 1)])
        assert (group["seeds"], group["hyperfit_seeds"]) == (2, [0, 1])
        assert group["mean_distance_m"] == pytest.approx(d.mean()) and group["std_distance_m"] == pytest.approx(d.std())
    with open(run / "eval" / "comparison.csv", newline="") as f:
        assert {r["hyperfit_seeds"] for r in csv.DictReader(f) if r["kind"] == "hypernetwork"} == {"0 1"}
    assert "(2) |" in (run / "eval" / "comparison.md").read_text()


def test_a_task_that_comes_back_gets_its_own_embedding_agent_and_matrix_column(fitted, tmp_path):
    """A fit over reaching -> pushing -> reaching. The second reaching is a position of its own: its
    embedding regresses the same source agent, its regenerated agent is agents/reaching@2, and eval scores a
    3 x 3 matrix and a comparison row for it against reaching's baselines."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(fitted / "ppo", run / "ppo")
    evaluate_run(run, EvalConfig(episodes=2), progress=False)
    tasks = ["reaching", "pushing", "reaching"]
    fit_hypernetwork(run, HyperfitConfig(**SMALL, tasks=tasks, epochs=2, steps_per_epoch=25), progress=False)
    directory = RunDir(run).hyperfit("numeric", 0)
    manifest = json.loads((directory / "manifest.json").read_text())
    assert [t["task"] for t in manifest["targets"]] == tasks
    assert manifest["targets"][2]["snapshot"] == manifest["targets"][0]["snapshot"]  # the same best reaching agent
    assert [m["task"] for m in manifest["match"] if m["after_task_index"] == 2] == ["reaching", "pushing", "reaching@2"]
    module = AgentHyperNet.load_from_checkpoint(directory / HYPERNET_CHECKPOINT, map_location="cpu")
    assert not torch.equal(module.hnet.embeddings[0], module.hnet.embeddings[2])  # two positions, two embeddings

    agents = regenerate(run, "numeric", 0)
    assert [a.name for a in agents] == ["reaching", "pushing", "reaching@2"]
    info = json.loads((agents[2] / "manifest.json").read_text())["regenerated"]
    assert info["task"] == "reaching" and info["label"] == "reaching@2" and info["task_index"] == 2

    report = evaluate_run(run, EvalConfig(episodes=2), progress=False)
    distance = json.loads((run / "eval" / "cl_metrics.json").read_text())["hypernetwork"]["distance"]["numeric"]
    assert distance["tasks"] == tasks and len(distance["matrix"]) == 3 and distance["matrix"][2][2] is not None
    kinds = {(g["task"], g["kind"]) for g in report["comparison"]}
    assert {("reaching@2", "baseline"), ("reaching@2", "hypernetwork")} <= kinds
    assert "## reaching@2" in (run / "eval" / "ratios.md").read_text()
