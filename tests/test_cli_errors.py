"""One-line errors of the command line for what a user can hit: a full disk under h5py, a
pipeline.json without a version."""

import json
import os

import h5py
import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.cli import _no_room


def test_a_full_disk_under_h5py_is_one_line_naming_the_file_and_errno(tmp_path):
    target = tmp_path / "shard_00000.h5"
    target.symlink_to("/dev/full")
    with pytest.raises(OSError) as caught:
        with h5py.File(target, "w") as f:
            f.create_dataset("x", data=np.zeros(1_000_000))
    assert "\n" in str(caught.value)  # h5py's own message spans lines
    message = _no_room(caught.value)
    assert message == f"{os.strerror(28)} (errno 28): {target}"


def test_a_pipeline_json_without_a_version_says_what_is_missing(tmp_path):
    from vcrl.pipeline import run_pipeline

    (tmp_path / "pipeline.json").write_text(json.dumps({"stage": "pipeline", "scale": "smoke", "stages": {}}))
    with pytest.raises(RunError, match="pipeline.json without a vcrl version") as caught:
        run_pipeline(tmp_path, "smoke", device="cpu", progress=False, echo=lambda *_: None)
    assert "None" not in str(caught.value)
