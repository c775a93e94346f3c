"""The 32-entry numeric state (thesis Table 4.1): which entry is what, in which unit, and its normalisation.

No simulator here: ``envs/robot.py`` normalises the states it reads with these ranges, and whoever
reads a recorded state (the ground-truth probe and its figure, the report) turns it back into
metres, radians and radians per second with ``denormalise_state``.
"""

from __future__ import annotations

import numpy as np

# Normalisation (thesis Table 4.1): each entry is divided by its range, then clipped to [-1, 1].
POSITION_RANGE_M = 2.0
EVEN_JOINT_RANGE_RAD = np.pi  # joints 0, 2, 4, 6: +-180 deg
ODD_JOINT_RANGE_RAD = np.deg2rad(126.0)  # joints 1, 3, 5: +-126 deg
JOINT_VELOCITY_RANGE_RAD_S = 10.0
JOINT_RANGES_RAD = np.array([EVEN_JOINT_RANGE_RAD if i % 2 == 0 else ODD_JOINT_RANGE_RAD for i in range(7)])

STATE_DIM = 32
STATE_LAYOUT = {  # entry slices of the numeric observation (thesis Table 4.1)
    "ee_pos": slice(0, 3),
    "ee_dir": slice(3, 6),
    "joint_pos": slice(6, 13),
    "joint_vel": slice(13, 20),
    "target_pos": slice(20, 23),
    "target_dir": slice(23, 26),
    "object_pos": slice(26, 29),
    "object_dir": slice(29, 32),
}
GROUP_UNITS = {
    "ee_pos": "m",
    "ee_dir": "",
    "joint_pos": "rad",
    "joint_vel": "rad/s",
    "target_pos": "m",
    "target_dir": "",
    "object_pos": "m",
    "object_dir": "",
}  # "": unitless

# (32,) per entry, in STATE_LAYOUT's order: normalised = physical / STATE_RANGE (before the clip)
STATE_RANGE = np.concatenate(
    [
        np.full(3, POSITION_RANGE_M),
        np.ones(3),
        JOINT_RANGES_RAD,
        np.full(7, JOINT_VELOCITY_RANGE_RAD_S),
        np.full(3, POSITION_RANGE_M),
        np.ones(3),
        np.full(3, POSITION_RANGE_M),
        np.ones(3),
    ]
)


def _suffix(unit: str) -> str:
    return "_" + unit.replace("/", "_") if unit else ""


def _entry_names() -> tuple[str, ...]:
    names = []
    for group, part in STATE_LAYOUT.items():
        count = part.stop - part.start
        labels = (
            "xyz" if count == 3 else [str(i) for i in range(count)]
        )  # positions and directions: x, y, z; joints: 0-6
        names += [f"{group}_{label}{_suffix(GROUP_UNITS[group])}" for label in labels]
    return tuple(names)


ENTRY_NAMES = _entry_names()  # e.g. ee_pos_x_m, ee_dir_x, joint_pos_0_rad, joint_vel_0_rad_s


# The entry groups of thesis Figure 5.2, in its order: group -> (entries, unit, title); the three
# direction vectors (unitless) share one panel.
def _entries(*groups: str) -> np.ndarray:
    return np.concatenate([np.arange(STATE_DIM)[STATE_LAYOUT[g]] for g in groups])


FIGURE_GROUPS = {
    "ee_pos": (_entries("ee_pos"), GROUP_UNITS["ee_pos"], "end-effector position"),
    "target_pos": (_entries("target_pos"), GROUP_UNITS["target_pos"], "target position"),
    "object_pos": (_entries("object_pos"), GROUP_UNITS["object_pos"], "object position"),
    "directions": (_entries("ee_dir", "target_dir", "object_dir"), "", "directions (end effector, target, object)"),
    "joint_pos": (_entries("joint_pos"), GROUP_UNITS["joint_pos"], "joint angles"),
    "joint_vel": (_entries("joint_vel"), GROUP_UNITS["joint_vel"], "joint velocities"),
}


def denormalise_state(normalised: np.ndarray) -> np.ndarray:
    """(..., 32) normalised entries (or absolute errors of them) -> the same in physical units."""
    return np.asarray(normalised, dtype=np.float64) * STATE_RANGE


def group_errors(physical_error: np.ndarray) -> dict[str, float]:
    """Mean of a (32,) per-entry physical error over each group: STATE_LAYOUT's eight and the pooled
    directions, named with their unit (``ee_pos_mean_m``, ..., ``directions_mean``)."""
    error = np.asarray(physical_error, dtype=np.float64)
    out = {
        f"{group}_mean{_suffix(GROUP_UNITS[group])}": float(error[part].mean()) for group, part in STATE_LAYOUT.items()
    }
    out["directions_mean"] = float(error[FIGURE_GROUPS["directions"][0]].mean())
    return out


def group_column(group: str) -> str:
    """The CSV column of a group's mean error (STATE_LAYOUT's groups and ``directions``)."""
    return "directions_mean" if group == "directions" else f"{group}_mean{_suffix(GROUP_UNITS[group])}"
