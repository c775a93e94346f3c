"""``vcrl run --dry-run`` (vcrl.dry_run): stages measured at a scale's real sizes, projected, nothing written."""

import math

import pytest
import torch

from vcrl.checkpoints import RunError
from vcrl.pipeline import dry_run
from vcrl.scales import SCALES


def smoke_iterations() -> dict[str, int]:
    """The iterations of the smoke scale's ppo-numeric and encode, from the scale's numbers alone."""
    scale = SCALES["smoke"]
    tasks = len(set(scale.tasks))
    agents = tasks * scale.seeds
    at_once = min(torch.get_num_threads(), agents)  # numeric agents side by side, one per core
    updates = math.ceil(scale.numeric_steps / (scale.numeric_envs * 250))  # a rollout: 250 steps of every instance
    shards = math.ceil(scale.record_points / (scale.record_envs * 249))  # a batch-episode: 249 points an instance
    validation = min(max(round(0.2 * scale.record_envs), 2), scale.record_envs - 2)  # at least 2 on each side
    steps_per_epoch = max(1, shards * (scale.record_envs - validation) * 249 // 256)
    learners = 3  # oracle, forgetting, csrl
    return {
        "ppo-numeric": math.ceil(agents / at_once) * updates,
        "encode": learners * scale.encode_seeds * len(scale.tasks) * scale.encode_epochs * steps_per_epoch,
    }


@pytest.mark.slow
def test_a_dry_run_measures_the_asked_stages_at_their_sizes_and_writes_nothing(tmp_path, monkeypatch):
    cwd, scratch = tmp_path / "cwd", tmp_path / "tmp"
    cwd.mkdir(), scratch.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.setenv("TMPDIR", str(scratch))  # the scratch directory goes here ...
    monkeypatch.setattr("tempfile.tempdir", None)
    lines = []
    costs = dry_run("smoke", device="cpu", stages=["ppo-numeric", "encode", "report"], echo=lines.append)

    expected = smoke_iterations()
    assert [c.stage for c in costs] == ["ppo-numeric", "encode", "report"]
    for cost in costs[:2]:
        m = cost.measured
        assert m.seconds_per_iteration > 0 and m.iterations > 0 and m.peak_bytes > 0
        assert m.total_iterations == expected[cost.stage]
        assert m.projected_seconds == pytest.approx(m.seconds_per_iteration * expected[cost.stage])
        assert cost.estimate.seconds >= 0
    assert costs[2].measured is None and costs[2].estimate.seconds > 0
    assert costs[1].measured.peak_bytes > 1e9  # the full-size CSRL hypernetwork and its Adam moments

    table = lines[-1].splitlines()
    assert table[0].startswith("Measured ") and "cores" in table[0] and "the smoke scale" in table[0]
    rows = {line.split(" | ")[0].strip("| "): line for line in table if line.startswith("| ")}
    assert set(rows) == {"stage", "ppo-numeric", "encode", "report", "total"}
    assert "not measured" in rows["report"]
    for name in ("ppo-numeric", "encode"):
        cells = [cell.strip() for cell in rows[name].strip("|").split("|")]
        assert cells[3] == f"{expected[name]:,}" and float(cells[2]) > 0 and cells[5].endswith("GB")
    assert list(cwd.iterdir()) == []
    assert list(scratch.glob("vcrl-dry-run-*")) == []  # ... and are gone afterwards


def test_an_unknown_stage_is_named_before_anything_runs():
    with pytest.raises(RunError, match="unknown stage bogus for the dry run: choose among ppo-numeric, record"):
        dry_run("smoke", device="cpu", stages=["bogus"], echo=lambda line: None)
