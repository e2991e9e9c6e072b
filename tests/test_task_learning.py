"""The hierarchy learns each task from its demonstrations alone: the sequence of skills and each
place's frame from real recordings of every task file (and of one written here, not in the
repository), a landmark found in the wrist depth image, and closed-loop episodes in which the
learned controller's skills lift and place an object, and pick it again after it was taken out of
the gripper."""

import json

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from conftest import last_json, made_once, run_script
from hmlfd import DEFAULT_SCENARIO, DIAGRAMS_DIR
from hmlfd.learning.places import learn_places
from hmlfd.world.scenario import load_scenario

# what each task file's demonstrations must teach: the object of each grasp, the frame of each release
LEARNED = {
    "nut_first": (["nut", "cup"], ["cup", "world"]),  # the nut into the cup where it stands; the box never moves
    "moving_box": (["cup", "nut", "cup"], ["box", "cup", "world"]),  # the box drawn anew: its frame, not the world's
    "two_nuts": (["cup", "nut_a", "nut_b", "cup"], ["world", "cup", "cup", "world"]),
}

# A task of our own, in the documented format (docs/tasks.md): the nut onto a tray that stands
# somewhere else in every episode.
TRAY_TASK = """
name: nut_on_moving_tray
description: The nut onto a tray drawn anew each episode.
objects:
- name: nut
  model: nut
  region: {low: [0.45, 0.30], high: [0.60, 0.45]}
landmarks:
- name: tray
  model: tray
  xy: [0.45, 0.05]
  xy_range: 0.06
steps:
- pick: nut
- place: nut
  onto: tray
  jitter: 0.01
"""


@pytest.fixture(scope="module")
def task_demos(tmp_path_factory):
    """Two demonstrations of each task file but task 2 (whose three are test_places.py's)."""
    def record(out):
        for name in LEARNED:
            run_script("record_demonstrations.py", "--task", DIAGRAMS_DIR / "tasks" / f"{name}.yaml", "--num-demos", 2,
                       "--seed", 0, "--out", out / f"{name}.h5", "--workers", 2, "--json", check=True)

    out, _ = made_once(tmp_path_factory, "task_demos", record)
    return {name: out / f"{name}.h5" for name in LEARNED}


@pytest.mark.parametrize("name", list(LEARNED))
def test_the_sequence_and_frames_are_learned_from_each_tasks_demonstrations(task_demos, name):
    skills = learn_places([task_demos[name]])
    sequence, frames = LEARNED[name]
    assert [p.object for p in skills.places] == sequence
    assert [p.frame for p in skills.places] == frames, [p.spreads for p in skills.places]
    # what comes next: from the start, the first pick; holding what the k-th grasp took, the k-th place
    labels = {(tuple(h), held): label for h, held, label in skills.decisions}
    assert labels[(0,) * len(sequence), None] == "pick 0"
    assert {label for (_, held), label in labels.items() if held == sequence[0]} >= {"place 0"}
    assert any(label == "done" for label in labels.values())


@pytest.fixture(scope="module")
def tray_task(tmp_path_factory, tiny_nut_skill):
    """The tray task written to a file of its own, two demonstrations of it, and a skill library of
    the tests' nut skill with the places learned from them (learn_places.py, as a user runs it)."""
    import shutil

    def make(out):
        task_file = out / "nut_on_moving_tray.yaml"
        task_file.write_text(TRAY_TASK)
        run_script("record_demonstrations.py", "--task", task_file, "--num-demos", 2, "--seed", 0, "--out",
                   out / "demos.h5", "--workers", 2, "--json", check=True)
        shutil.copytree(tiny_nut_skill[0], out / "library")
        proc = run_script("learn_places.py", "--data", out / "demos.h5", "--out", out / "library", "--json", check=True)
        return last_json(proc.stdout)

    out, learned = made_once(tmp_path_factory, "tray_task", make)
    return out / "nut_on_moving_tray.yaml", out / "library", learned


def test_a_task_file_not_in_the_repository_is_learned_from_its_demonstrations(tray_task):
    _, _, learned = tray_task
    assert learned["sequence"] == ["nut"] and learned["frames"] == ["tray"]
    place = learned["places"][0]
    assert abs(place["offset"][2] - 0.012) < 0.01  # set onto the tray's 12 mm top (models/objects/tray.shape.yaml)
    assert np.hypot(*place["offset"][:2]) < 0.02  # about its middle (the teacher's jitter: 1 cm)


def test_the_learned_hierarchy_lifts_and_places_and_picks_again_after_a_drop(tray_task):
    """Closed loop on the tray task, the learned controller and the tests' (barely trained) nut
    skill: the nut is found, lifted (step 1 passes) and set onto the tray, found in the depth image
    where this episode put it (step 2 passes). With take_held, the nut is taken out of the gripper
    mid-carry: the fingers close on nothing, the controller decides "pick 0" again, and the task
    is still done."""
    task_file, library, _ = tray_task
    proc = run_script("evaluate_policy.py", "--task", task_file, "--skills", library, "--modes", "hierarchical",
                      "--episodes", 1, "--seed", 100000, "--json", check=True)
    episode = last_json(proc.stdout)["episodes"][0]
    messages = [m for _, m in episode["events"]]
    assert episode["step_success"] == [1, 1], messages
    assert any(m.startswith("place 1: the tray found at") for m in messages), messages
    proc = run_script("evaluate_policy.py", "--task", task_file, "--skills", library, "--modes", "hierarchical",
                      "--episodes", 1, "--seed", 100000, "--perturb", "take_held", "--json", check=True)
    episode = last_json(proc.stdout)["episodes"][0]
    messages = [m for _, m in episode["events"]]
    assert "take_held: the nut taken out of the gripper" in episode["perturbation"]
    assert "place 1 (nut): the fingers closed on nothing, the nut is lost" in messages, messages
    lost = messages.index("place 1 (nut): the fingers closed on nothing, the nut is lost")
    assert messages[lost + 1].startswith("pick 1 (nut): skill takes over (decided pick 0"), messages
    assert episode["success"] and episode["step_success"] == [1, 1], messages


def test_the_demonstration_curve_learns_from_the_first_n_and_runs_the_hierarchy(tray_task, tmp_path):
    """demonstration_curve.py on the tray task: the task learned from the first 1 and 2
    demonstrations, each in a library of its own beside the same grasp skill, one held-out episode
    each; bad counts and modes are refused in one line."""
    from conftest import run_in_process

    task_file, library, _ = tray_task
    out = tmp_path / "curve.json"
    proc = run_script("demonstration_curve.py", "--data", library.parent / "demos.h5", "--skills", library, "--task",
                      task_file, "--demos", "2,1", "--episodes", 1, "--out", out, "--figure", tmp_path / "curve.png",
                      "--json", check=True)
    curve = last_json(proc.stdout)
    assert [c["demos"] for c in curve["counts"]] == [1, 2] and curve == json.loads(out.read_text())
    assert all(c["sequence"] == ["nut"] and c["hierarchical"]["n"] == 1 for c in curve["counts"])
    assert (tmp_path / "curve.png").stat().st_size > 0
    for bad, message in ((["--demos", "0"], "counts of at least 1"), (["--demos", "a"], "whole numbers"),
                         (["--modes", "lstm"], "hierarchical and/or fixed_order")):
        proc = run_in_process("demonstration_curve.py", "--data", library.parent / "demos.h5", "--skills", library,
                              "--out", tmp_path / "bad.json", *bad)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_a_landmark_is_found_in_the_depth_image_within_a_centimetre(scenario):
    """The box of moving_box where an episode drew it (off its place, turned), seen from the
    hierarchy's first look beside where the demonstrations had it: the middle of its walls' extent
    lies within 1 cm of its true middle."""
    from hmlfd.kinematics.ur10_ik import Ur10Kinematics
    from hmlfd.replay.episode import WRIST_DEPTH_PORT
    from hmlfd.replay.place_executor import PRIOR_LOOK_OFFSETS
    from hmlfd.replay.wrist_depth import find, locate_band, wrist_points
    from hmlfd.world.episodes import sample_episode, set_episode_world
    from hmlfd.world.station import build_station, set_robot_configuration, station_handles
    from pydrake.systems.framework import DiagramBuilder

    moving = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "moving_box.yaml")
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(moving))
    diagram = builder.Build()
    h = station_handles(station, moving)
    kin = Ur10Kinematics.from_plant(h.plant, h.plant.CreateDefaultContext(), h.arm, h.gripper,
                                    moving.station.gripper.tcp_frame)
    camera = next(c.config for c in moving.station.cameras if c.depth_port == WRIST_DEPTH_PORT)
    K = np.array(camera.MakeCameras()[1].core().intrinsics().intrinsic_matrix())
    errors = []
    for seed in (1, 2, 3):
        spec = sample_episode(moving, seed)
        x, y, yaw = spec.landmark_poses[0]
        prior = np.array([0.6, -0.5])  # where the demonstrations' box stood on average
        X_tcp = RigidTransform(RotationMatrix.MakeXRotation(np.pi),
                               [prior[0] + PRIOR_LOOK_OFFSETS[0][0], prior[1] + PRIOR_LOOK_OFFSETS[0][1],
                                moving.hierarchy.search_height])
        q = kin.solve(X_tcp, moving.station.arm.home).q
        context = diagram.CreateDefaultContext()
        station_context = station.GetMyMutableContextFromRoot(context)
        set_robot_configuration(station, station_context, moving, q, moving.station.gripper.max_opening)
        set_episode_world(h.plant, h.plant.GetMyMutableContextFromRoot(context), moving.task, spec)
        points = wrist_points(station.GetOutputPort(WRIST_DEPTH_PORT).Eval(station_context),
                              station.GetOutputPort(f"{camera.name}_pose").Eval(station_context), K, X_tcp,
                              moving.hierarchy.self_margin)
        found = find(points, "box", prior, 0.0, locate_band("box")[1] + 0.2)
        assert found is not None, seed
        errors.append(float(np.linalg.norm(found[0] - [x, y])))
        assert abs(found[1] - 0.05) < 0.01  # its walls' top, 50 mm (models/objects/box.shape.yaml)
    assert max(errors) < 0.01, errors
