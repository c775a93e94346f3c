"""`vcrl rollout` end to end: the Rerun recording, the contact sheet, the summary and bad input."""

import json
import os
import subprocess
import sys

import numpy as np
from click.testing import CliRunner
from PIL import Image

from tests.conftest import rerun_rows
from vcrl.cli import main
from vcrl.envs.robot import EPISODE_STEPS, STATE_LAYOUT

VCRL = [sys.executable, "-m", "vcrl.cli"]


def test_rollout_writes_a_recording_with_camera_and_state_entities(tmp_path):
    rrd, sheet, summary = tmp_path / "r.rrd", tmp_path / "sheet.png", tmp_path / "summary.json"
    result = CliRunner().invoke(
        main,
        [
            "rollout",
            "--task",
            "reaching",
            "--policy",
            "scripted",
            "--rerun",
            f"save:{rrd}",
            "--contact-sheet",
            str(sheet),
            "--summary",
            str(summary),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    rows = rerun_rows(rrd)
    assert rows["/reaching/env0/camera"] == EPISODE_STEPS
    for name in STATE_LAYOUT:
        assert rows[f"/reaching/env0/state/{name}"] == EPISODE_STEPS
    for name in ("action", "reward", "distance_m"):
        assert rows[f"/reaching/env0/{name}"] == EPISODE_STEPS
    report = json.loads(summary.read_text())["rollouts"][0]
    assert report["task"] == "reaching" and report["success_rate"] == 1.0  # the scripted solver
    image = np.asarray(Image.open(sheet))
    assert image.shape[0] == 224 + 14 and image.shape[1] == 11 * 224  # t = 0, 25, ..., 250
    assert not list(tmp_path.glob(".*partial*"))  # no temporary files left behind


def test_random_rollout_of_both_tasks_and_the_contact_sheet_shows_them(tmp_path):
    sheet = tmp_path / "sheet.png"
    result = CliRunner().invoke(
        main,
        ["rollout", "--rerun", "none", "--contact-sheet", str(sheet), "--summary", str(tmp_path / "s.json"), "--quiet"],
    )
    assert result.exit_code == 0, result.output
    assert "reaching" in result.output and "pushing" in result.output
    image = np.asarray(Image.open(sheet)).astype(int)
    pushing_row = image[224 + 14 :]
    # the pushing row shows the green box and the red square
    assert ((pushing_row[..., 1] - pushing_row[..., 0]) > 80).sum() > 20
    assert ((pushing_row[..., 0] - pushing_row[..., 1]) > 80).sum() > 20


def test_bad_options_give_one_line_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["rollout", "--task", "stacking"])
    assert result.exit_code == 2 and "'stacking' is not one of" in result.output
    result = runner.invoke(main, ["rollout", "--rerun", "carrier-pigeon"])
    assert result.exit_code == 2 and "unknown Rerun sink 'carrier-pigeon'" in result.output
    result = runner.invoke(main, ["rollout", "--episodes", "0"])
    assert result.exit_code == 2 and "--episodes" in result.output


def test_missing_vulkan_driver_names_the_setup_command(tmp_path):
    env = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "no-such-driver.json"))
    proc = subprocess.run(
        VCRL
        + [
            "rollout",
            "--task",
            "reaching",
            "--rerun",
            "none",
            "--quiet",
            "--contact-sheet",
            str(tmp_path / "s.png"),
            "--summary",
            str(tmp_path / "s.json"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: SAPIEN found no Vulkan rendering device") and "scripts/setup.sh" in last
    assert not (tmp_path / "s.png").exists()


def test_help_explains_every_option():
    result = CliRunner().invoke(main, ["rollout", "--help"])
    assert result.exit_code == 0
    for option in (
        "--task",
        "--policy",
        "--episodes",
        "--num-envs",
        "--seed",
        "--rerun",
        "--contact-sheet",
        "--summary",
    ):
        assert option in result.output
