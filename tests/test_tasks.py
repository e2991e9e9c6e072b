"""Tasks as data: every task file in diagrams/tasks/ is done by the scripted teacher in the real
physics, a task file that is not in the repository records, evaluates and plots with no code
change, the expert answers from a perturbed state of a task other than task 2, and every kind of
bad task file gets one clear line."""


import h5py
import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.analysis import Simulator

from conftest import advance_teacher_while, expert_episode, last_json, run_in_process, run_script
from hmlfd import DEFAULT_SCENARIO, DIAGRAMS_DIR
from hmlfd.errors import HmlfdError
from hmlfd.recording.episode import build_record_diagram, run_episode
from hmlfd.recording.teacher_plans import DONE
from hmlfd.world.episodes import sample_episode, set_episode_world
from hmlfd.world.models import task_body
from hmlfd.world.scenario import load_scenario
from hmlfd.world.station import set_robot_at_home, station_handles
from hmlfd.world.task import load_task

TASK_FILES = sorted((DIAGRAMS_DIR / "tasks").glob("*.yaml"))

# A task of the documented format that the repository does not hold: the nut onto a tray, the
# cup into the box, and the nut back onto the table (the test writes it to a temporary file).
NEW_TASK = """\
name: nut_on_tray
objects:
- name: nut
  model: nut
  region: {low: [0.45, 0.30], high: [0.60, 0.45]}
- name: cup
  model: cup
  region: {low: [0.55, -0.10], high: [0.75, 0.10]}
landmarks:
- name: box
  model: box
  xy: [0.6, -0.5]
- name: tray
  model: tray
  xy: [0.40, -0.25]
steps:
- pick: nut
- place: nut
  onto: tray
  jitter: 0.03
- pick: cup
- place: cup
  into: box
- pick: nut
- place: nut
  onto: table
  region: {low: [0.40, 0.15], high: [0.50, 0.25]}
"""


def test_the_repository_holds_task_2_and_three_more():
    names = {p.stem for p in TASK_FILES}
    assert {"task2", "nut_first", "moving_box", "two_nuts"} <= names
    two_nuts = load_task(DIAGRAMS_DIR / "tasks" / "two_nuts.yaml")
    assert two_nuts.num_steps >= 8 and len({o.model for o in two_nuts.objects}) < len(two_nuts.objects)
    assert any(lm.moves for lm in load_task(DIAGRAMS_DIR / "tasks" / "moving_box.yaml").landmarks)
    first = load_task(DIAGRAMS_DIR / "tasks" / "nut_first.yaml")
    assert first.steps[1].into == "cup" and first.support(1, "cup") == "table"  # into an object never placed


@pytest.mark.parametrize("path", TASK_FILES, ids=lambda p: p.stem)
def test_each_tasks_teacher_finishes_an_episode(path):
    scenario = load_scenario(DEFAULT_SCENARIO, path)
    result = run_episode(build_record_diagram(scenario), sample_episode(scenario, 3))
    assert result.success, result.message
    assert result.step_success.tolist() == [1] * scenario.task.num_steps
    steps = np.round(result.data["step_index"][:, 0]).astype(int)
    assert set(range(scenario.task.num_steps)) <= set(steps.tolist())
    assert result.data["object_poses"].shape[1] == 7 * len(scenario.task.objects)
    assert result.data["landmark_poses"].shape[1] == 7 * len(scenario.task.landmarks)


def test_a_moving_landmark_stands_where_the_episode_draws_it_and_stays(tmp_path):
    scenario = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "moving_box.yaml")
    specs = [sample_episode(scenario, s) for s in range(40)]
    boxes = np.array([s.landmark_poses[0] for s in specs])
    assert np.all(np.abs(boxes[:, :2] - [0.6, -0.5]) <= 0.1) and np.ptp(boxes[:, 0]) > 0.1
    assert np.all(np.abs(boxes[:, 2]) <= np.radians(30)) and np.ptp(boxes[:, 2]) > np.radians(30)
    # the objects are drawn as task 2 draws them: the box's own draw comes after theirs
    task2 = load_scenario(DEFAULT_SCENARIO)
    assert specs[5].object_poses == sample_episode(task2, 5).object_poses
    rd = build_record_diagram(scenario)
    result = run_episode(rd, specs[7], until=12.0)  # the cup goes into the box within the first 12 s
    box = result.data["landmark_poses"][:, :3]
    assert np.allclose(box, [*boxes[7, :2], 0.0], atol=1e-6)  # where it was drawn, all along (locked)
    assert result.step_success[:2].tolist() == [1, 1]


def test_a_task_file_not_in_the_repository_records_evaluates_and_plots(tmp_path):
    task_file = tmp_path / "nut_on_tray.yaml"
    task_file.write_text(NEW_TASK)
    demos = tmp_path / "demos.h5"
    proc = run_script("record_demonstrations.py", "--task", task_file, "--num-demos", 2, "--seed", 0,
                      "--out", demos, "--json", check=True)
    summary = last_json(proc.stdout)
    assert summary["succeeded"] == 2 and summary["task"] == "nut_on_tray"
    names = ["pick_nut", "place_nut_on_tray", "pick_cup", "place_cup_in_box", "pick_nut", "place_nut_on_table"]
    assert sorted(summary["step_success"]) == sorted(set(names))
    with h5py.File(demos, "r") as f:
        data = f["data"]
        assert data.attrs["env"] == "hmlfd-nut_on_tray"
        assert [n.decode() for n in data.attrs["objects"]] == ["nut", "cup"]
        assert [n.decode() for n in data.attrs["landmarks"]] == ["box", "tray"]
        demo = data["demo_0"]
        assert demo.attrs["step_success"].tolist() == [1] * 6
        assert demo["obs/object_poses"].shape[1] == 14 and demo["obs/landmark_poses"].shape[1] == 14
    proc = run_script("open_with_robomimic.py", demos, check=True)  # robomimic's own reader
    opened = last_json(proc.stdout)
    assert opened["task"] == "nut_on_tray" and opened["train"]["demos"] == 2 and opened["valid"]["demos"] == 0
    assert opened["train"]["obs"]["object_poses"] == [10, 14] and opened["train"]["obs"]["landmark_poses"] == [10, 14]
    assert opened["train"]["obs"]["rgb_left"] == [10, 128, 128, 3] and opened["train"]["actions"] == [10, 7]
    out = tmp_path / "evaluation.json"
    proc = run_script("evaluate_policy.py", "--task", task_file, "--modes", "scripted", "--episodes", 1,
                      "--out", out, "--figure", tmp_path / "evaluation.png", "--json", check=True)
    document = last_json(proc.stdout)
    assert document["task"] == "nut_on_tray" and document["step_names"] == names
    assert document["modes"]["scripted"]["success_rate"] == 1.0 and (tmp_path / "evaluation.png").stat().st_size > 0
    proc = run_script("plot_demonstrations.py", "--data", demos, "--out", tmp_path / "plots", check=True)
    assert (tmp_path / "plots" / "ee_paths_3d.png").stat().st_size > 0


def test_the_expert_finishes_another_task_after_the_held_object_was_taken_away():
    """nut_first: while the teacher (in expert mode, as DAgger asks it) carries the nut to the cup,
    the nut is taken out of the gripper and set down on the table. The teacher reads from the
    task's relations that it was dropped, picks it again, and finishes every step."""
    scenario = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "nut_first.yaml")
    rd, context, simulator, h, plant_context = expert_episode(scenario, seed=4)
    plant, spec = h.plant, sample_episode(scenario, 4)
    demo_context = rd.demonstrator.GetMyContextFromRoot(context)
    messages = []
    advance_teacher_while(rd, context, simulator, lambda plan: not (plan.step == 1 and plan.phase == 0), messages)
    advance_teacher_while(rd, context, simulator, lambda plan: True, messages, until=context.get_time() + 0.8)  # mid-carry
    x, y, yaw = spec.object_poses[1]
    nut = task_body(plant, "nut")
    plant.SetFreeBodyPose(plant_context, nut, RigidTransform([x + 0.03, y, 0.0]))
    plant.SetFreeBodySpatialVelocity(plant_context, nut, SpatialVelocity.Zero())
    advance_teacher_while(rd, context, simulator, lambda plan: True, messages, until=90.0)
    plan = rd.demonstrator.plan(demo_context)
    assert "the nut was dropped" in messages, messages
    assert plan.status == DONE, plan.message
    assert rd.monitor.final_scores(rd.monitor.GetMyContextFromRoot(context)).tolist() == [1, 1, 1, 1]


BAD_TASKS = {
    "unknown model": (NEW_TASK.replace("model: cup", "model: mug"), "unknown model 'mug'"),
    "a name used twice": (NEW_TASK.replace("- name: cup", "- name: nut"), "the name 'nut' is used twice"),
    "a place of an object not held": (NEW_TASK.replace("- place: cup", "- place: nut"), "places the nut, which is not held"),
    "a relation to an unknown target": (NEW_TASK.replace("into: box", "into: crate"), "unknown target 'crate'"),
    "a start region off the table": (NEW_TASK.replace("high: [0.60, 0.45]", "high: [0.60, 0.90]"), "is off the table"),
    "a start region out of reach": (NEW_TASK.replace("{low: [0.55, -0.10], high: [0.75, 0.10]}",
                                                     "{low: [0.95, -0.10], high: [1.10, 0.10]}"), "is out of reach"),
    "a missing key": (NEW_TASK.replace("  model: nut\n", ""), "object 'nut' has no model"),
    "a misspelt key": (NEW_TASK.replace("region: {low: [0.45", "regoin: {low: [0.45"), "regoin"),
    "a pick of what lies in another object": (NEW_TASK.replace("""- pick: cup
- place: cup
  into: box
""", """- pick: cup
- place: cup
  onto: table
  region: {low: [0.60, -0.10], high: [0.70, 0.0]}
- pick: nut
- place: nut
  into: cup
  drop: true
- pick: nut
- place: nut
  into: box
"""), "lies in the cup: no top-down grasp reaches it"),
    "a step with neither pick nor place": (NEW_TASK.replace("- pick: cup\n", "- into: box\n"), "needs exactly one of pick"),
    "a task that ends holding an object": (NEW_TASK[:NEW_TASK.rindex("- place: nut")], "leaves the nut in the gripper"),
    "a place onto a container's rim": (NEW_TASK.replace("onto: tray", "onto: box"), "nothing stands on its rim"),
}


@pytest.mark.parametrize("case", BAD_TASKS, ids=lambda c: c.replace(" ", "_"))
def test_a_bad_task_file_gets_one_clear_line(tmp_path, case):
    text, message = BAD_TASKS[case]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(HmlfdError) as e:
        load_task(path)
    assert message in str(e.value) and "\n" not in str(e.value) and str(path) in str(e.value)


def test_a_bad_task_file_stops_the_recorder_before_anything_is_written(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(BAD_TASKS["unknown model"][0])
    out = tmp_path / "demos.h5"
    proc = run_in_process("record_demonstrations.py", "--task", path, "--num-demos", 1, "--out", out)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "unknown model 'mug'" in lines[0] and not out.exists()
    proc = run_in_process("evaluate_policy.py", "--task", tmp_path / "missing.yaml", "--modes", "scripted")
    assert proc.returncode == 2 and "task file not found" in proc.stderr


def test_two_instances_of_one_model_are_told_apart():
    scenario = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "two_nuts.yaml")
    rd = build_record_diagram(scenario)
    plant = station_handles(rd.station, scenario).plant
    context = plant.CreateDefaultContext()
    spec = sample_episode(scenario, 2)
    set_episode_world(plant, context, scenario.task, spec)
    a, b = (plant.EvalBodyPoseInWorld(context, task_body(plant, n)).translation()[:2] for n in ("nut_a", "nut_b"))
    assert np.allclose(a, spec.object_poses[1][:2]) and np.allclose(b, spec.object_poses[2][:2])
    assert task_body(plant, "nut_a").index() != task_body(plant, "nut_b").index()


def test_a_task_file_round_trips_through_a_dataset(tmp_path):
    """A dataset embeds the scenario with its task, so the file that recorded it is not needed to
    read it back."""
    from hmlfd.world.scenario import scenario_from_yaml, scenario_to_yaml

    scenario = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "two_nuts.yaml")
    again = scenario_from_yaml(scenario_to_yaml(scenario))
    assert again.task == scenario.task and scenario_to_yaml(again) == scenario_to_yaml(scenario)


def test_the_predicate_monitor_records_a_step_reached_out_of_order(scenario):
    """With no step index to follow (a learned policy's episode), a later step whose predicate
    holds is scored even though an earlier one never passed: with the cup standing in the box
    from the start, step 2 passes and step 1 (never seen held) is scored failed."""
    from pydrake.systems.framework import DiagramBuilder

    from hmlfd.recording.episode import add_task_monitor
    from hmlfd.world.station import build_station

    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    monitor = add_task_monitor(builder, station, scenario)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    station_context = station.GetMyMutableContextFromRoot(context)
    set_robot_at_home(station, station_context, scenario)
    station.GetInputPort("joint_command").FixValue(station_context, scenario.station.arm.home)
    station.GetInputPort("gripper_command").FixValue(station_context, [scenario.station.gripper.max_opening])
    plant = station_handles(station, scenario).plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_episode_world(plant, plant_context, scenario.task, sample_episode(scenario, 1))
    plant.SetFreeBodyPose(plant_context, task_body(plant, "cup"), RigidTransform([0.6, -0.5, 0.0105]))
    Simulator(diagram, context).AdvanceTo(0.25)
    scores = monitor.GetOutputPort("step_success").Eval(monitor.GetMyContextFromRoot(context))
    assert scores.tolist() == [0, 1, -1, -1, -1, -1]
