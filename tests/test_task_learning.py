"""The hierarchy learns each task from its demonstrations alone: the sequence of skills and each
place's frame from real recordings of every task file (and of one written here, not in the
repository), a landmark found in the wrist depth image, which of two nuts in the cup is gone, and
closed-loop episodes in which the learned controller's skills lift and place an object, and pick
it again after it was taken out of the gripper."""

import json
from dataclasses import replace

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


def test_a_landmark_is_found_in_the_depth_image_within_a_centimetre():
    """The box of moving_box where an episode drew it (off its place, turned), seen from the
    hierarchy's first look beside where the demonstrations had it: the middle of its walls' extent
    lies within 1 cm of its true middle."""
    from conftest import station_with_arm_over
    from hmlfd.replay.place_executor import PRIOR_LOOK_OFFSETS
    from hmlfd.replay.wrist_depth import find, locate_band
    from hmlfd.world.episodes import sample_episode, set_episode_world

    moving = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "moving_box.yaml")
    prior = np.array([0.6, -0.5])  # where the demonstrations' box stood on average
    rig = station_with_arm_over(moving, RigidTransform(
        RotationMatrix.MakeXRotation(np.pi), [prior[0] + PRIOR_LOOK_OFFSETS[0][0], prior[1] + PRIOR_LOOK_OFFSETS[0][1],
                                              moving.hierarchy.search_height]))
    errors = []
    for seed in (1, 2, 3):
        spec = sample_episode(moving, seed)
        x, y, yaw = spec.landmark_poses[0]
        set_episode_world(rig.handles.plant, rig.handles.plant.GetMyMutableContextFromRoot(rig.context), moving.task,
                          spec)
        found = find(rig.points(), "box", prior, 0.0, locate_band("box")[1] + 0.2)
        assert found is not None, seed
        errors.append(float(np.linalg.norm(found[0] - [x, y])))
        assert abs(found[1] - 0.05) < 0.01  # its walls' top, 50 mm (models/objects/box.shape.yaml)
    assert max(errors) < 0.01, errors


def test_a_nut_taken_out_of_the_cup_is_missed_there_and_looked_for_where_the_other_started(task_demos):
    """Two nuts in the cup as two_nuts' demonstrations left them (nut_b on nut_a), seen from the
    grasp skill's close look: both there, nothing missed. nut_b taken out: nut_b missed. nut_a
    taken out (nut_b falls to the floor): one of the two is missed, the one believed on top; the
    search for it then also looks where the other one started. Both out: both missed."""
    from conftest import station_with_arm_over
    from hmlfd.replay.grasp_executor import missing_inside, search_guesses
    from hmlfd.replay.skill_kit import HierarchyState, SkillKit
    from hmlfd.replay.task_controller import Beliefs

    two_nuts = load_scenario(DEFAULT_SCENARIO, DIAGRAMS_DIR / "tasks" / "two_nuts.yaml")
    skills = learn_places([task_demos["two_nuts"]])
    into = {p.object: p.settled for p in skills.places if p.frame == "cup"}
    assert into["nut_b"][2] > into["nut_a"][2] + 0.015, into  # the second nut lies on the first
    cup = np.array([0.62, 0.0, 0.0])
    beliefs = Beliefs().at("cup", cup).put_in("nut_a", "cup", into["nut_a"]).put_in("nut_b", "cup", into["nut_b"])
    state = HierarchyState(beliefs=beliefs, place=2)  # nut_b's pick, for the search below
    out_a, out_b = RigidTransform([0.45, 0.40, 0.0]), RigidTransform([0.66, 0.40, 0.0])
    nut_on_floor = RigidTransform(cup + [into["nut_a"][0], into["nut_a"][1], 0.008])
    X_tcp = RigidTransform(RotationMatrix.MakeXRotation(np.pi), cup + [0.03, 0.02, two_nuts.hierarchy.view_height])
    cases = {
        "both in": ({"nut_a": nut_on_floor, "nut_b": RigidTransform(cup + into["nut_b"])}, []),
        "nut_b out": ({"nut_a": nut_on_floor, "nut_b": out_b}, ["nut_b"]),
        "nut_a out": ({"nut_a": out_a, "nut_b": nut_on_floor}, ["nut_b"]),
        "both out": ({"nut_a": out_a, "nut_b": out_b}, ["nut_a", "nut_b"]),
    }
    for case, (nuts, missed) in cases.items():
        rig = station_with_arm_over(two_nuts, X_tcp, {"cup": RigidTransform(cup), **nuts})
        kit = SkillKit({}, two_nuts.hierarchy, rig.kinematics, {}, two_nuts.hierarchy.motion.joint_lower,
                       two_nuts.hierarchy.motion.joint_upper, skills)
        assert missing_inside(kit, state, rig.points(), "cup", cup[:2], 0.0) == missed, case
    # nut_b missed: its pick (place 2) looks where it was taken, where it started, then where nut_a started
    lost = replace(state, beliefs=beliefs.at("nut_b", None))
    guesses = [g[0] for g in search_guesses(kit, lost, "nut_b")]
    assert np.linalg.norm(guesses[-1] - np.asarray(skills.start["nut_a"][:2])) < 1e-9, guesses
