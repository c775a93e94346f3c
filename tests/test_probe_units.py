"""The ground-truth probe's errors as thesis Figure 5.2 draws them: per entry in metres, radians and
radians per second, per entry group, against iterations over the whole sequence, on a validation
sample spread over every validation shard."""

import csv
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from tests.conftest import TASKS
from vcrl.encode import TaskData, error_columns, validation_sample
from vcrl.state_layout import ENTRY_NAMES, FIGURE_GROUPS, STATE_DIM, STATE_LAYOUT, denormalise_state, group_column


def test_a_normalised_probe_error_becomes_metres_radians_and_radians_per_second():
    error = np.zeros(STATE_DIM)
    error[[0, 3, 6, 7, 13, 26]] = 0.05  # ee x, ee direction x, joints 0 and 1, joint velocity 0, object x
    columns = error_columns(error)
    assert columns["ee_pos_x_m"] == pytest.approx(0.1)  # positions: +-2 m
    assert columns["ee_dir_x"] == pytest.approx(0.05)  # directions: unitless, in [-1, 1] already
    assert columns["joint_pos_0_rad"] == pytest.approx(0.05 * np.pi)  # even joints: +-180 deg
    assert columns["joint_pos_1_rad"] == pytest.approx(0.05 * np.deg2rad(126.0))  # odd joints: +-126 deg
    assert columns["joint_vel_0_rad_s"] == pytest.approx(0.5)  # velocities: +-10 rad/s
    assert columns["object_pos_x_m"] == pytest.approx(0.1) and columns["target_pos_x_m"] == 0.0
    assert columns["ee_pos_mean_m"] == pytest.approx(0.1 / 3) and columns["joint_vel_mean_rad_s"] == pytest.approx(
        0.5 / 7
    )
    assert columns["directions_mean"] == pytest.approx(0.05 / 9)  # the three direction vectors pooled
    assert columns["mean_abs_error"] == pytest.approx(0.3 / 32)  # normalised, as before
    assert list(columns)[-STATE_DIM:] == list(ENTRY_NAMES)


def test_denormalising_undoes_the_environments_normalisation(rng):
    from vcrl.envs.robot import RAW_STATE_LAYOUT, normalise_state

    raw = {name: rng.uniform(-0.5, 0.5, (5, part.stop - part.start)) for name, part in RAW_STATE_LAYOUT.items()}
    in_order = np.zeros((5, STATE_DIM))
    for name, part in RAW_STATE_LAYOUT.items():
        in_order[:, part] = raw[name]
    np.testing.assert_allclose(denormalise_state(normalise_state(raw, clip=False)), in_order, rtol=1e-6, atol=1e-7)
    assert sorted(i for entries, _, _ in FIGURE_GROUPS.values() for i in entries) == list(range(STATE_DIM))
    assert ENTRY_NAMES[STATE_LAYOUT["joint_vel"]] == tuple(f"joint_vel_{i}_rad_s" for i in range(7))


def test_the_validation_sample_spreads_over_every_validation_shard(encoded, tmp_path, monkeypatch):
    import vcrl.encode

    run, _ = encoded
    source, data_dir = run / "data" / "reaching", tmp_path / "data" / "reaching"
    shutil.copytree(source, data_dir)
    for path in sorted(source.glob("shard_00000*")):  # a second shard, as a longer recording would have
        shutil.copy(path, data_dir / path.name.replace("shard_00000", "shard_00001"))
    manifest = json.loads((data_dir / "manifest.json").read_text())
    manifest["shards"] = [0, 1]
    (data_dir / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setattr(vcrl.encode, "MAX_VAL_POINTS", 100)
    data = TaskData.load(tmp_path, "reaching")
    per_shard = manifest["num_envs"] * (manifest["frames_per_episode"] - 2)
    assert len(data.val_indices) == len(data.val["state"]) == 100
    assert set(data.val_indices // per_shard) == {0, 1}  # not the first 100 validation points of shard 0
    assert np.all(np.diff(data.val_indices) > 0)
    np.testing.assert_array_equal(TaskData.load(tmp_path, "reaching").val_indices, data.val_indices)  # every learner's
    indices = np.arange(10_000)
    assert len(validation_sample(indices, 4096)) == 4096 and validation_sample(indices[:50], 100).tolist() == list(
        range(50)
    )


def test_probe_csv_has_physical_and_group_columns_against_iterations_and_the_figure_a_panel_per_group(encoded):
    from vcrl.cl_metrics import forgetting_summary

    run, out = encoded
    with open(out / "probe_errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    header = set(rows[0])
    groups = {group_column(g) for g in FIGURE_GROUPS} | {group_column(g) for g in STATE_LAYOUT}
    assert {
        "learner",
        "seed",
        "training_task",
        "phase_step",
        "iteration",
        "order",
        "eval_task",
        "mean_abs_error",
    } <= header
    assert groups | set(ENTRY_NAMES) <= header and "directions_mean" in groups and "joint_vel_mean_rad_s" in groups
    for learner in ("oracle", "forgetting", "csrl"):
        mine = [r for r in rows if r["learner"] == learner]
        first = [r for r in mine if r["training_task"] == TASKS[0]]
        second = [r for r in mine if r["training_task"] == TASKS[1]]
        assert all(r["iteration"] == r["phase_step"] for r in first)
        start = max(int(r["iteration"]) for r in first)  # the first task's last step
        assert all(int(r["iteration"]) == start + int(r["phase_step"]) for r in second)
    for r in rows:  # errors of positions in metres are below the workspace (2 m); of velocities below 2 x 10 rad/s
        assert 0 <= float(r["ee_pos_mean_m"]) < 2 and 0 <= float(r["joint_vel_mean_rad_s"]) < 20
    reference = json.loads((out / "manifest.json").read_text())["probe_reference"]
    assert all(groups <= set(reference[task]) for task in TASKS)
    with Image.open(out / "forgetting.png") as image:
        width, height = image.size
    assert width > 2 * height and width > 2000  # a row per task, six group panels per row
    summary = {s["learner"]: s for s in forgetting_summary(run)}
    assert set(summary) == {"oracle", "forgetting", "csrl"}
    assert all(0 < s["positions_own"]["ee_pos_mean_m"] < 2 for s in summary.values())
