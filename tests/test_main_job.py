"""The main job's bookkeeping: a stage whose command prints no JSON summary, or whose summary lacks
a figure, fails loudly instead of writing nulls into summary.json."""

import pytest

from hmlfd.errors import HmlfdError
from hmlfd.main_job import run_stage, stage_commands, summarize, SIZES


def test_a_stage_that_prints_no_json_summary_fails_loudly(tmp_path):
    # --help exits 0 and prints no JSON line: the stage must not pass as done with a null summary
    with pytest.raises(HmlfdError, match="not its JSON summary"):
        run_stage("plots", [["plot_demonstrations.py", "--help", "--json"]], tmp_path)
    assert "usage" in (tmp_path / "logs" / "plots.log").read_text()
    assert run_stage("plots", [["plot_demonstrations.py", "--help"]], tmp_path)["results"] == [None]  # no --json asked


def test_a_summary_missing_a_figure_names_it(tmp_path):
    names = [name for name, _ in stage_commands(tmp_path, SIZES["quick"], 1)]
    figures = {
        "demos": [{"succeeded": 3, "attempted": 3, "wall_s": 1.0}],
        "nut_piles": [{"num_piles": 6, "settled_fraction": 1.0, "mean_positive_cells": 4.0}],
        "cup_piles": [{"num_piles": 4, "settled_fraction": 1.0, "mean_positive_cells": 3.0}],
        "skills": [{"train_piles": 5, "train_s": 1.0, "valid": {}}, {"train_piles": 3, "train_s": 1.0, "valid": {}}],
        "places": [{"places": [{"object": "cup", "frame": "world", "offset": [0.6, -0.5, 0.02], "spread": [0.01] * 3}],
                    "demos": 3}],
        "policy": [{"action_type_macro_f1": 0.9, "joint_rmse": {}, "gripper_rmse_mm": {}, "train_s": 1.0, "chunk": 10}],
        "privileged": [{"joint_rmse": {}, "train_s": 1.0, "chunk": 10}],
        "evaluate": [{"modes": {"scripted": {"success_rate": 1.0}}, "num_episodes": 2, "seed": 100000}],
    }
    stages = {name: {"wall_s": 1.0, "results": figures.get(name, [None])} for name in names}
    summary = summarize(tmp_path, "quick", stages)
    assert summary["evaluation"]["modes"]["scripted"]["success_rate"] == 1.0 and summary["total_wall_s"] == len(names)
    del stages["evaluate"]["results"][0]["num_episodes"]
    with pytest.raises(HmlfdError, match="stage evaluate's JSON summary has no num_episodes"):
        summarize(tmp_path, "quick", stages)
    stages["policy"]["results"] = [None]
    with pytest.raises(HmlfdError, match="stage policy left no JSON summary"):
        summarize(tmp_path, "quick", stages)


def test_the_main_job_runs_any_task(tmp_path):
    """Every stage of a task file takes it; the hierarchy and its stand-in are evaluated on each.
    A task whose landmark is drawn anew per episode has no fixed box frame for the LSTM's
    features: it goes without the policy stages, and evaluates the teacher and the hierarchy."""
    from hmlfd import DIAGRAMS_DIR

    moving = DIAGRAMS_DIR / "tasks" / "moving_box.yaml"
    for task, lstm in ((DIAGRAMS_DIR / "tasks" / "nut_first.yaml", True), (moving, False)):
        plan = dict(stage_commands(tmp_path, SIZES["quick"], 1, task))
        assert ("policy" in plan and "privileged" in plan) == lstm
        evaluate = plan["evaluate"][0]
        modes = evaluate[evaluate.index("--modes") + 1].split(",")
        assert {"scripted", "hierarchical", "fixed_order"} <= set(modes) and ("lstm" in modes) == lstm
        for name in ("demos", "evaluate", "replay", "diagrams"):
            assert plan[name][0][plan[name][0].index("--task") + 1] == str(task), name
