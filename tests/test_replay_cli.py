"""The replay commands as a user runs them: evaluate_policy.py, replay.py, embed_controller.py."""

import json
import shutil

import numpy as np
import pytest

from conftest import last_json, run_in_process, run_script, stop_after_first, without_wall_times


@pytest.fixture(scope="module")
def nut_library(tiny_nut_skill, tmp_path_factory):
    """The tests' tiny nut skill, with hand-written place skills of one nut pick (conftest)."""
    from conftest import nut_place_library

    return nut_place_library(tiny_nut_skill[0], tmp_path_factory.mktemp("library") / "library")


def test_evaluate_policy_reports_its_modes_on_the_same_seeds(tiny_policy, nut_library, tmp_path):
    out = tmp_path / "eval.json"
    modes = ("scripted", "lstm", "hierarchical", "fixed_order")
    proc = run_script("evaluate_policy.py", "--policy", tiny_policy[0], "--skills", nut_library, "--episodes", 2,
                      "--seed", 100000, "--seconds", 0.6, "--modes", ",".join(modes), "--out", out,
                      "--figure", tmp_path / "eval.png", "--json", check=True)
    summary = last_json(proc.stdout)
    assert summary == json.loads(out.read_text())
    assert set(summary["modes"]) == set(modes)
    for mode, s in summary["modes"].items():
        assert s["n"] == 2 and s["success_rate"] == 0.0  # 0.6 s cannot finish the task
        assert s["step_success"] == [0.0] * 6  # nor can it pass a step
    assert sorted((e["mode"], e["seed"]) for e in summary["episodes"]) == sorted(
        (m, seed) for m in modes for seed in (100000, 100001))
    assert all(e["sim_time"] == pytest.approx(0.6) for e in summary["episodes"])
    assert (tmp_path / "eval.png").stat().st_size > 10_000
    assert "hierarchical" in proc.stdout and "task" in proc.stdout  # the table


def test_evaluate_policy_bad_inputs(tiny_policy, tmp_path):
    proc = run_in_process("evaluate_policy.py", "--policy", tmp_path / "nothing", "--modes", "lstm")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "nothing" in proc.stderr
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "policy.pt").write_bytes(b"not a checkpoint")
    proc = run_in_process("evaluate_policy.py", "--policy", junk, "--modes", "lstm")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "policy.pt" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--modes", "hierarchical")
    assert proc.returncode == 2 and "--skills" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--skills", tmp_path, "--modes", "fixed_order")
    assert proc.returncode == 2 and "no place skills in this library" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--modes", "scripted", "--perturb", "shake")
    assert proc.returncode == 2 and "--perturb" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--modes", "lstm,flying")
    assert proc.returncode == 2 and "flying" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--policy", tiny_policy[0], "--modes", "lstm", "--pose-noise", "0.01")
    assert proc.returncode == 2 and "for mode privileged" in proc.stderr
    proc = run_in_process("evaluate_policy.py", "--modes", "scripted", "--pose-bias", "-0.01")
    assert proc.returncode == 2 and "--pose-bias" in proc.stderr


def test_embedding_example_drives_its_own_plant(tiny_policy):
    proc = run_script("embed_controller.py", "--policy", tiny_policy[0], "--seconds", 0.55, "--json", check=True)
    result = last_json(proc.stdout)
    assert result["controller_steps"] == 6  # 10 Hz: samples at 0, 0.1, ..., 0.5
    assert result["finite"] and len(result["joint_command"]) == 6
    assert np.isfinite(result["gripper_command"])


def test_evaluate_policy_resumes_a_stopped_run(tiny_policy, tmp_path):
    common = ["--policy", tiny_policy[0], "--modes", "scripted,lstm", "--episodes", 3, "--seed", 100000,
              "--seconds", 1.5]
    whole = tmp_path / "whole.json"
    run_script("evaluate_policy.py", *common, "--out", whole, check=True)
    stopped = tmp_path / "stopped.json"
    code, stderr = stop_after_first(["evaluate_policy.py", *common, "--out", stopped], stopped, "episodes")
    assert code == 130, stderr
    part = json.loads(stopped.read_text())
    assert part["complete"] is False and 1 <= len(part["episodes"]) < 6
    assert "--resume" in stderr
    proc = run_script("evaluate_policy.py", *common, "--resume", stopped, "--json", check=True)
    assert f"{len(part['episodes'])} of 6 episodes already finished" in proc.stdout
    resumed = last_json(proc.stdout)
    assert resumed == json.loads(stopped.read_text())
    assert resumed["complete"] is True
    assert without_wall_times(resumed, "episodes") == without_wall_times(
        json.loads(whole.read_text()), "episodes")
    # another seed, or another policy, is refused in one line and leaves the file as it was
    before = stopped.read_text()
    proc = run_in_process("evaluate_policy.py", *common[:-4], "--seed", 7, "--seconds", 1.5, "--resume", stopped)
    assert proc.returncode == 2 and "another seed" in proc.stderr and "Traceback" not in proc.stderr
    other = tmp_path / "other_policy"
    shutil.copytree(tiny_policy[0], other)
    (other / "metrics.json").write_text((other / "metrics.json").read_text() + " ")
    proc = run_in_process("evaluate_policy.py", "--policy", other, *common[2:], "--resume", stopped)
    assert proc.returncode == 2 and "another policy" in proc.stderr
    proc = run_in_process("evaluate_policy.py", *common, "--resume", tmp_path / "nowhere.json")
    assert proc.returncode == 2 and "no such file" in proc.stderr
    assert stopped.read_text() == before


def test_the_readme_embedding_snippet_runs_in_a_diagram_of_your_own(tiny_policy, tmp_path, monkeypatch):
    """The README's LearnedController snippet, as written there (at most 15 lines), in the
    embedding example's plant: the cameras it places see the scene, and the controller steps
    and commands the arm."""
    import importlib.util
    import re

    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from hmlfd import REPO_ROOT

    readme = (REPO_ROOT / "README.md").read_text()
    snippet = re.search(r"\*\*Embed\*\*.*?```python\n(.*?)```", readme, re.S).group(1)
    assert len(snippet.strip().splitlines()) <= 15 and "LearnedController" in snippet
    spec = importlib.util.spec_from_file_location("embed_controller", REPO_ROOT / "scripts" / "embed_controller.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    builder = DiagramBuilder()
    plant, scene_graph, arm, gripper, to_arm, to_fingers = example.build_my_plant(builder)
    (tmp_path / "policy").symlink_to(tiny_policy[0])
    monkeypatch.chdir(tmp_path)
    yours = dict(builder=builder, plant=plant, scene_graph=scene_graph, arm=arm, gripper=gripper, to_arm=to_arm,
                 to_fingers=to_fingers)
    exec(snippet, yours)
    controller = yours["controller"]
    assert [c.port for c in controller.cameras] == ["rgb_left", "rgb_right"]
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetPositions(plant.GetMyMutableContextFromRoot(context), arm, example.HOME)
    to_arm.set_initial_position(to_arm.GetMyMutableContextFromRoot(context), example.HOME)
    Simulator(diagram, context).AdvanceTo(0.35)
    assert controller.samples_taken(context) == 4  # 10 Hz: 0, 0.1, 0.2, 0.3
    own = controller.GetMyContextFromRoot(context)
    image = controller.GetInputPort("rgb_left").Eval(own).data
    assert image.shape == (128, 128, 4) and image[..., :3].std() > 5  # a rendered scene, not one colour
    command = controller.GetOutputPort("joint_command").Eval(own)
    assert command.shape == (6,) and np.all(np.isfinite(command)) and np.abs(command - example.HOME).max() < 0.5


def test_evaluation_summarizes_the_teachers_finished_episodes(tmp_path):
    """evaluate_policy.py --modes scripted on two held-out seeds, to the end: the teacher
    finishes both, and the summary's rates and mean time are those of its episodes."""
    proc = run_script("evaluate_policy.py", "--modes", "scripted", "--episodes", 2, "--seed", 100000, "--out",
                      tmp_path / "eval.json", "--json", check=True)
    summary = last_json(proc.stdout)
    scripted, episodes = summary["modes"]["scripted"], summary["episodes"]
    assert [e["step_success"] for e in episodes] == [[1] * 6, [1] * 6] and all(e["success"] for e in episodes)
    assert scripted["n"] == 2 and scripted["success_rate"] == 1.0 and scripted["step_success"] == [1.0] * 6
    assert scripted["mean_sim_time"] == pytest.approx(np.mean([e["sim_time"] for e in episodes]))
    assert 20 < scripted["mean_sim_time"] < 60  # the teacher's task takes about half a minute


def test_summarize_counts_passed_steps_per_mode():
    """Rates from episodes that pass some steps: a failed step and a step never reached both
    count as not passed; each mode apart; a mode with no episode has no figures."""
    from hmlfd.replay.evaluate import summarize

    def record(mode, steps, sim_time):
        return {"mode": mode, "seed": 0, "success": steps == [1] * 6, "step_success": steps, "sim_time": sim_time}

    records = [record("lstm", [1] * 6, 30.0), record("lstm", [1, 1, 0, -1, -1, -1], 50.0),
               record("lstm", [1, -1, -1, -1, -1, -1], 40.0), record("hierarchical", [1, 1, 1, 1, 1, 0], 60.0)]
    summary = summarize(records, ["lstm", "hierarchical", "privileged"], 6)
    assert summary["lstm"]["n"] == 3 and summary["lstm"]["success_rate"] == pytest.approx(1 / 3)
    assert summary["lstm"]["step_success"] == pytest.approx([1.0, 2 / 3, 1 / 3, 1 / 3, 1 / 3, 1 / 3])
    assert summary["lstm"]["mean_sim_time"] == pytest.approx(40.0)
    assert summary["lstm"]["mean_success_sim_time"] == pytest.approx(30.0)  # the one that finished
    assert summary["hierarchical"]["mean_success_sim_time"] is None
    assert summary["hierarchical"]["success_rate"] == 0.0 and summary["hierarchical"]["step_success"] == [1.0] * 5 + [0.0]
    assert summary["privileged"]["n"] == 0 and summary["privileged"]["success_rate"] is None
