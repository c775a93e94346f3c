"""Continual World's metrics on hand-made matrices, worked out by hand."""

import math

import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.cl_metrics import DISTANCE, PROBE_ERROR, SUCCESS, cl_metrics

# success rates: R[k, i] after training ended on task k, on task i (three tasks)
SUCCESS_MATRIX = [
    [0.9, 0.1, 0.0],
    [0.6, 0.8, 0.2],
    [0.3, 0.7, 1.0],
]


def test_average_performance_is_the_last_rows_mean_and_forgetting_the_drop_since_its_own_phase():
    m = cl_metrics(SUCCESS_MATRIX, SUCCESS)
    assert m["average_performance"] == pytest.approx((0.3 + 0.7 + 1.0) / 3)
    assert m["forgetting"] == pytest.approx([0.9 - 0.3, 0.8 - 0.7, 0.0])  # the last task forgets nothing
    assert m["mean_forgetting"] == pytest.approx((0.6 + 0.1 + 0.0) / 3)  # over all K tasks, as Continual World
    assert "forward_transfer" not in m  # no reference, no transfer


def test_forward_transfer_is_the_fraction_of_the_references_gap_to_the_best_score_closed():
    reference = [0.9, 0.6, 0.5]  # each task trained alone
    m = cl_metrics(SUCCESS_MATRIX, SUCCESS, reference)
    # (R[i, i] - b_i) / (1 - b_i): 0 / 0.1, 0.2 / 0.4, 0.5 / 0.5
    assert m["forward_transfer"] == pytest.approx([0.0, 0.5, 1.0])
    assert m["mean_forward_transfer"] == pytest.approx(0.5)


def test_forward_transfer_from_training_curves_uses_their_areas():
    # task 0 rises linearly 0 -> 1 (area 0.5) where the reference stays at 0.2 (area 0.2): (0.5 - 0.2) / 0.8
    curves = [[(0.0, 0.0), (1.0, 1.0)], [(0.0, 0.4), (0.5, 0.8), (1.0, 0.8)], [(0.0, 1.0)]]
    reference_curves = [[(0.0, 0.2), (1.0, 0.2)], [(0.0, 0.0), (1.0, 0.8)], [(0.0, 1.0), (1.0, 1.0)]]
    m = cl_metrics(SUCCESS_MATRIX, SUCCESS, [0.2, 0.8, 1.0], curves, reference_curves)
    area_1 = (0.5 * (0.4 + 0.8) / 2 + 0.5 * 0.8) / 1.0  # 0.7, against the reference's 0.4
    assert m["forward_transfer"][:2] == pytest.approx([0.3 / 0.8, (area_1 - 0.4) / 0.6])
    assert math.isnan(m["forward_transfer"][2])  # a reference at the best score: undefined, and left out of the mean
    assert m["mean_forward_transfer"] == pytest.approx((0.3 / 0.8 + (area_1 - 0.4) / 0.6) / 2)


def test_for_distances_and_errors_lower_is_better_so_forgetting_is_a_rise():
    errors = np.array([[0.2, 0.9], [0.5, 0.1]])  # probe errors: task 0 forgotten, task 1 learnt
    m = cl_metrics(errors, PROBE_ERROR, reference=[0.2, 0.4])
    assert m["average_performance"] == pytest.approx(0.3)
    assert m["forgetting"] == pytest.approx([0.5 - 0.2, 0.0])
    assert m["forward_transfer"] == pytest.approx([0.0, (0.4 - 0.1) / 0.4])  # (b - x) / b: best is 0
    assert cl_metrics(errors, DISTANCE)["mean_forgetting"] == pytest.approx(0.15)


def test_a_repeated_task_counts_at_each_of_its_positions():
    # reaching, pushing, reaching (as CW20 repeats its ten tasks): the second reaching is its own column
    m = cl_metrics([[0.8, 0.0, 0.8], [0.2, 0.9, 0.2], [0.9, 0.4, 0.9]], SUCCESS)
    assert m["num_tasks"] == 3 and m["forgetting"] == pytest.approx([-0.1, 0.5, 0.0])  # relearnt: negative forgetting


def test_a_matrix_that_is_not_square_or_a_reference_of_the_wrong_length_is_a_one_line_error():
    with pytest.raises(RunError, match="K x K"):
        cl_metrics([[0.1, 0.2]], SUCCESS)
    with pytest.raises(RunError, match="one score per task"):
        cl_metrics(SUCCESS_MATRIX, SUCCESS, reference=[0.1, 0.2])


def _probe_rows(learner, tasks, errors):
    """probe_errors.csv rows of one learner: errors[k][i] at the last of two evaluations of phase k on task i."""
    rows = []
    for k, task in enumerate(tasks):
        for step in (5, 10):
            for i in range(k + 1):
                value = errors[k][i] if step == 10 else 9.0  # the phase's earlier evaluation must not count
                rows.append(
                    {
                        "learner": learner,
                        "seed": 0,
                        "training_task": task,
                        "phase_step": step,
                        "iteration": 10 * k + step,
                        "order": k * 10**9 + step,
                        "eval_task": tasks[i],
                        "device": "cpu",
                        "mean_abs_error": value,
                    }
                )
    return rows


def test_eval_writes_the_srl_learners_matrices_metrics_heat_maps_report_and_recording(tmp_path):
    from tests.conftest import rerun_rows
    from vcrl.checkpoints import write_csv
    from vcrl.report import _cl_metrics_section
    from vcrl.rerun_io import RerunSink, open_recording
    from vcrl.run_recording import _log_cl_metrics
    from vcrl.scoring import write_cl_metrics

    tasks = ["reaching", "pushing", "pressing"]
    oracle = [[0.1], [0.1, 0.2], [0.1, 0.2, 0.3]]
    forgetting = [[0.1], [0.4, 0.2], [0.5, 0.3, 0.15]]
    write_csv(
        tmp_path / "encode" / "probe_errors.csv",
        _probe_rows("oracle", tasks, oracle) + _probe_rows("forgetting", tasks, forgetting),
    )
    metrics = write_cl_metrics(tmp_path)["srl"]
    assert metrics["forgetting"]["matrix"] == [[0.1, None, None], [0.4, 0.2, None], [0.5, 0.3, 0.15]]
    assert metrics["forgetting"]["forgetting"] == pytest.approx([0.4, 0.1, 0.0])
    # areas under each phase's curve (the step-5 evaluation at 9.0, the step-10 one at the matrix's value)
    oracle_area, own_area = (9.0 + 0.3) / 2, (9.0 + 0.15) / 2
    assert metrics["forgetting"]["forward_transfer"] == pytest.approx(
        [0.0, 0.0, (oracle_area - own_area) / oracle_area]
    )
    assert metrics["forgetting"]["forward_transfer_basis"] == "areas under the training curves"
    assert metrics["oracle"]["mean_forgetting"] == pytest.approx(0.0)
    for name in ("cl_metrics.json", "cl_srl_oracle.csv", "cl_srl_forgetting.csv", "cl_srl.png", "cl_srl_curves.png"):
        assert (tmp_path / "eval" / name).is_file(), name
    assert "2: pressing" in (tmp_path / "eval" / "cl_srl_forgetting.csv").read_text().splitlines()[0]
    section = "\n".join(_cl_metrics_section(tmp_path))
    assert f"| forgetting | 1 | 0.3167 | +0.4000, +0.1000, +0.0000 | +0.1667 | {0.15 / 9.3 / 3:+.4f} | – |" in section
    with open_recording(RerunSink("save", str(tmp_path / "run.rrd")), "test") as rec:
        _log_cl_metrics(rec, tmp_path)
    rows = rerun_rows(tmp_path / "run.rrd")
    assert rows["/cl/srl/forgetting/matrix"] == 1 and rows["/cl/srl/forgetting/probe_error/0-reaching"] == 3


def test_the_srl_matrix_takes_each_phases_last_evaluation_averaged_over_seeds(tmp_path):
    """A hand-made probe_errors.csv: two seeds, two phases, an earlier evaluation in each phase that
    must not count, and rows of another learner that must not leak in."""
    import csv

    from vcrl.cl_metrics import PHASE, srl_matrices
    from vcrl.run_dir import RunDir

    rows = []
    for seed, errors in (("0", {0: (0.5, 0.3), 1: (0.4, 0.2)}), ("1", {0: (0.7, 0.5), 1: (0.6, 0.4)})):
        for phase, task in ((0, "reaching"), (1, "pushing")):
            early, last = errors[0 if phase == 0 else 1]
            scored = ["reaching"] if phase == 0 else ["reaching", "pushing"]
            for step, value in ((10, early + 1.0), (20, last)):  # the step-10 evaluation is not the phase's last
                for i, eval_task in enumerate(scored):
                    rows.append(
                        {
                            "learner": "csrl",
                            "seed": seed,
                            "order": phase * PHASE + step,
                            "training_task": task,
                            "eval_task": eval_task,
                            "mean_abs_error": value + 0.01 * i,
                        }
                    )
    rows.append(dict(rows[2], learner="oracle", mean_abs_error=9.0))
    path = RunDir(tmp_path).probe_errors
    path.parent.mkdir(parents=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    csrl = srl_matrices(tmp_path)["csrl"]
    assert csrl["tasks"] == ["reaching", "pushing"] and csrl["seeds"] == 2
    # phase 0, last evaluations 0.3 (seed 0) and 0.5 (seed 1); phase 1: 0.2 / 0.4 on reaching, +0.01 on pushing
    np.testing.assert_allclose(csrl["matrix"], [[0.4, np.nan], [0.3, 0.31]])


def test_srl_forward_transfer_is_continual_worlds_from_the_areas_under_each_phases_probe_curve(tmp_path):
    """FT_i = (AUC_i^b - AUC_i) / AUC_i^b for errors (Continual World's (AUC_i - AUC_i^b) / (1 - AUC_i^b) with
    the best score 0 instead of 1), each AUC the mean of the phase's probe curve on its own task: two learners
    that end a phase at the same error differ when one got there sooner."""
    from vcrl.checkpoints import write_csv
    from vcrl.cl_metrics import PHASE, run_cl_metrics

    curves = {  # learner -> phase -> errors on the phase's task at steps 10, 20, 40 of the phase
        "oracle": {0: (0.5, 0.3, 0.1), 1: (0.8, 0.4, 0.2)},
        "csrl": {0: (0.5, 0.3, 0.1), 1: (0.4, 0.3, 0.2)},
    }
    rows = []
    for learner, phases in curves.items():
        for phase, errors in phases.items():
            for seed, shift in (("0", -0.01), ("1", 0.01)):  # averaged over seeds: the shifts cancel
                for step, error in zip((10, 20, 40), errors):
                    for eval_task in ("reaching", "pushing")[: phase + 1]:
                        own = eval_task == ("reaching", "pushing")[phase]
                        rows.append(
                            {
                                "learner": learner,
                                "seed": seed,
                                "training_task": ("reaching", "pushing")[phase],
                                "order": phase * PHASE + step,
                                "eval_task": eval_task,
                                "mean_abs_error": (error if own else 0.7) + shift,
                            }
                        )
    write_csv(tmp_path / "encode" / "probe_errors.csv", rows)
    csrl = run_cl_metrics(tmp_path)["srl"]["csrl"]

    def area(e):  # trapezoids over progress 0.25, 0.5, 1.0, divided by the 0.75 they span
        return (0.25 * (e[0] + e[1]) / 2 + 0.5 * (e[1] + e[2]) / 2) / 0.75

    oracle_area, csrl_area = area(curves["oracle"][1]), area(curves["csrl"][1])
    assert oracle_area == pytest.approx(0.4) and csrl_area == pytest.approx(0.2833333)
    assert csrl["forward_transfer"] == pytest.approx([0.0, (oracle_area - csrl_area) / oracle_area])
    assert csrl["forward_transfer_basis"] == "areas under the training curves"
    np.testing.assert_allclose(np.diag(np.array(csrl["matrix"], dtype=float)), [0.1, 0.2])  # equal ends ...
    ends = cl_metrics(np.array([[0.1, np.nan], [0.7, 0.2]]), PROBE_ERROR, reference=[0.1, 0.2])
    assert ends["forward_transfer"] == pytest.approx([0.0, 0.0])  # ... so the end-of-phase ratio saw no transfer


def test_the_agent_hypernetwork_reports_no_forward_transfer():
    """Its only reference is the agent it regenerates: a transfer against it would measure fidelity instead."""
    from vcrl.cl_metrics import hypernetwork_matrices

    score = {"success_rate": 1.0, "mean_distance_m": 0.1}
    fit = {
        "tasks": ["reaching", "pushing"],
        "obs": "numeric",
        "regulariser": True,
        "seed": 0,
        "scores": {(0, 0): score, (1, 0): score, (1, 1): score},
        "reference": {0: score, 1: score},
    }
    matrices = hypernetwork_matrices({"numeric-seed0": fit})
    for key, value in (("success", 1.0), ("distance", 0.1)):
        entry = matrices[key]["numeric"]
        assert "forward_transfer" not in entry and "mean_forward_transfer" not in entry
        assert entry["reference"] == [value, value] and entry["mean_forgetting"] == 0.0


def test_the_agent_hypernetworks_spread_over_fits_is_each_fits_own_metrics(tmp_path):
    """Two fits of two tasks: success after the sequence 1.0, 0.5 and 0.6, 0.2 (own phases 1.0 and 0.5, 0.8 and
    0.4): averages 0.75 and 0.4, forgetting (0 + 0) / 2 = 0 and (0.2 + 0) / 2 = 0.1."""
    from vcrl.checkpoints import write_json
    from vcrl.cl_metrics import hypernetwork_matrices, sequence_table
    from vcrl.report import _cl_metrics_section
    from vcrl.scoring import CL_METRICS

    def fit(after_own: list[float], last: list[float], seed: int) -> dict:
        score = lambda s: {"success_rate": s, "mean_distance_m": 1.0 - s}  # noqa: E731
        return {
            "tasks": ["reaching", "pushing"],
            "obs": "numeric",
            "regulariser": True,
            "seed": seed,
            "scores": {(0, 0): score(after_own[0]), (1, 0): score(last[0]), (1, 1): score(last[1])},
            "reference": {0: score(1.0), 1: score(0.5)},
        }

    fits = {"0:numeric-seed0": fit([1.0, 0.5], [1.0, 0.5], 0), "1:numeric-seed0": fit([0.8, 0.2], [0.6, 0.2], 0)}
    matrices = hypernetwork_matrices(fits)
    success = matrices["success"]["numeric"]
    assert success["seeds"] == 2 and success["average_performance"] == pytest.approx((0.75 + 0.4) / 2)
    over = success["over_seeds"]
    assert over["seeds"] == list(fits)
    assert over["average_performance"] == pytest.approx({"mean": 0.575, "std": 0.175})
    assert over["mean_forgetting"] == pytest.approx({"mean": 0.05, "std": 0.05})
    assert over["mean_forward_transfer"] is None
    distance = matrices["distance"]["numeric"]["over_seeds"]
    assert distance["average_performance"] == pytest.approx({"mean": 0.425, "std": 0.175})
    row = next(line for line in sequence_table({"hypernetwork": matrices}).splitlines() if "regenerated" in line)
    assert "| 2 | 0.575 ± 0.175 | 0.050 ± 0.050 | – | 0.425 ± 0.175 | 0.050 ± 0.050 | – |" in row
    write_json(tmp_path / "eval" / CL_METRICS, {"srl": {}, "hypernetwork": matrices, "sequence": {}})
    section = "\n".join(_cl_metrics_section(tmp_path))
    assert "| numeric | 2 | 0.575 ± 0.1750 | +0.1000, +0.0000 | +0.0500 ± 0.0500 |" in section


def test_each_seeds_metrics_give_the_mean_and_standard_deviation_over_the_seeds(tmp_path):
    from vcrl.checkpoints import write_csv
    from vcrl.cl_metrics import run_cl_metrics
    from vcrl.report import _cl_metrics_section
    from vcrl.scoring import write_cl_metrics

    tasks = ["reaching", "pushing"]
    seed0, seed1 = [[0.1], [0.3, 0.2]], [[0.2], [0.6, 0.2]]  # forgetting 0.2 and 0.4; averages 0.25 and 0.4
    rows = _probe_rows("ewc", tasks, seed0) + [dict(r, seed=1) for r in _probe_rows("ewc", tasks, seed1)]
    write_csv(tmp_path / "encode" / "probe_errors.csv", rows)
    over = run_cl_metrics(tmp_path)["srl"]["ewc"]["over_seeds"]
    assert over["seeds"] == ["0", "1"]
    assert over["average_performance"] == pytest.approx({"mean": (0.25 + 0.4) / 2, "std": 0.075})
    assert over["mean_forgetting"] == pytest.approx({"mean": (0.1 + 0.2) / 2, "std": 0.05})
    assert over["mean_forward_transfer"] is None  # no oracle in this run
    write_cl_metrics(tmp_path)
    assert "| ewc | 2 | 0.3250 ± 0.0750 | +0.3000, +0.0000 | +0.1500 ± 0.0500 | – | – |" in "\n".join(
        _cl_metrics_section(tmp_path)
    )
