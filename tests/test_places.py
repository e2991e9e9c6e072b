"""The hierarchy's place skills: learned from real recorded demonstrations, the wrist depth
camera's view of a cup and a nut located, and the place skill moving the simulated arm."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from conftest import last_json, made_once, run_script
from hmlfd.errors import HmlfdError
from hmlfd.learning.places import learn_places, load_place_skills


@pytest.fixture(scope="module")
def three_demos(tmp_path_factory):
    """Three demonstrations recorded by the real teacher (frames need more than one to compare)."""
    def record(out):
        run_script("record_demonstrations.py", "--num-demos", 3, "--seed", 40, "--out", out / "demos.h5",
                   "--workers", 2, "--json", check=True)

    out, _ = made_once(tmp_path_factory, "three_demos", record)
    return out / "demos.h5"


def test_place_skills_are_learned_from_the_demonstrations_release_segments(three_demos, scenario, tmp_path):
    proc = run_script("learn_places.py", "--data", three_demos, "--out", tmp_path / "library", "--json", check=True)
    summary = last_json(proc.stdout)
    skills = load_place_skills(tmp_path / "library")
    places = skills.places
    assert summary["demos"] == 3 and summary["sequence"] == ["cup", "nut", "cup"]
    # the box never moved between demonstrations: agreeing in its frame says nothing the world's does not
    assert [(p.object, p.frame) for p in places] == [("cup", "world"), ("nut", "cup"), ("cup", "world")]
    box_xy = np.array([0.6, -0.5])  # where tasks/task2.yaml puts the box
    assert np.all(np.abs(np.array(places[0].offset[:2]) - box_xy) < 0.10)  # the box's opening (models/objects/box.shape.yaml)
    assert places[0].offset[2] < 0.05  # let go just above the box's floor
    # the nut over the cup's axis, above its rim; it falls to the cup's floor (8 mm)
    assert np.hypot(*places[1].offset[:2]) < 0.01
    cup_height = 0.10  # models/objects/cup.shape.yaml
    assert cup_height < places[1].offset[2] < cup_height + 0.06
    assert abs(places[1].settled[2] - 0.008) < 0.006
    assert places[1].spreads["cup"] < places[1].spreads["world"]
    assert skills.models == {"cup": "cup", "nut": "nut", "box": "box"}
    # what comes next, in the states the demonstrations went through
    labels = {(tuple(h), held): label for h, held, label in skills.decisions}
    assert labels[(1, 0, 0), None] == "pick 1" and labels[(1, 1, 0), None] == "pick 2"
    assert labels[(0, 0, 0), "cup"] == "place 0" and labels[(1, 0, 0), "nut"] == "place 1"
    assert labels[(0, 1, 1), None] == "done"


def test_one_demonstration_frames_each_release_by_what_it_lies_over(recorded):
    """With a single demonstration no frame can agree better than another: the nut is let go over
    the cup, the cup over the box (a landmark), and the last cup over nothing but the table."""
    skills = learn_places([recorded["h5"]])
    assert skills.demos == 1
    assert [(p.object, p.frame) for p in skills.places] == [("cup", "box"), ("nut", "cup"), ("cup", "world")]
    assert np.hypot(*skills.places[0].offset[:2]) < 0.03  # about the box's middle


def test_place_skills_refuse_what_cannot_teach_them(recorded, tmp_path):
    not_a_dataset = tmp_path / "bad.h5"
    not_a_dataset.write_bytes(b"not hdf5")
    proc = run_script("learn_places.py", "--data", not_a_dataset, "--out", tmp_path / "library")
    assert proc.returncode == 2 and "not a readable HDF5 dataset" in proc.stderr
    with pytest.raises(HmlfdError, match="no place skills"):
        load_place_skills(tmp_path / "library")
    (tmp_path / "library").mkdir()
    (tmp_path / "library" / "places.json").write_text('{"format": 2, "places": [{"object": "cup"}]}')
    with pytest.raises(HmlfdError, match="not a place skills file"):
        load_place_skills(tmp_path / "library")
    (tmp_path / "library" / "places.json").write_text('{"format": 1, "places": []}')
    with pytest.raises(HmlfdError, match="format 1, expected 2; learn them again"):
        load_place_skills(tmp_path / "library")
    skills = learn_places([recorded["h5"]])
    skills.decisions[0][2] = "pick 7"
    skills.save(tmp_path / "library")
    with pytest.raises(HmlfdError, match="a bad decision example"):
        load_place_skills(tmp_path / "library")


@pytest.mark.parametrize("name, where, tcp_offset", [("cup", [0.62, -0.47, 0.01], [0.03, 0.02]),
                                                     ("nut", [0.55, 0.40, 0.0], [-0.02, 0.01])])
def test_a_round_object_is_located_in_the_wrist_depth_image(scenario, name, where, tcp_offset):
    """The rendered wrist depth image of a cup in the box, and of a nut on the table, seen from
    view_height with the camera a few cm off the object's axis: the fitted circle's centre is
    within 5 mm of the object's true axis."""
    from conftest import station_with_arm_over
    from hmlfd.replay.wrist_depth import locate, support_height

    cfg = scenario.hierarchy
    X_tcp = RigidTransform(RotationMatrix.MakeXRotation(np.pi),
                           [where[0] + tcp_offset[0], where[1] + tcp_offset[1], where[2] + cfg.view_height])
    others = {"cup": RigidTransform([0.7, 0.1, 0.0]), "nut": RigidTransform([0.5, 0.45, 0.0])}
    others[name] = RigidTransform(RotationMatrix.MakeZRotation(0.4), where)
    points = station_with_arm_over(scenario, X_tcp, others).points()
    floor = support_height(points, cfg.support_bin)
    guess = np.array(where[:2]) + [0.025, -0.02]  # where the hierarchy last let it go: a few cm off
    found = locate(points, name, guess, floor)  # how high and how far: from models/objects/<name>.shape.yaml
    assert found is not None
    assert np.linalg.norm(found[0] - where[:2]) < 0.005, found
    assert locate(points, name, [0.2, 0.6], floor) is None  # bare table


def test_a_place_skill_carries_to_its_target_and_lets_go(scenario, tiny_nut_skill, tmp_path):
    """The controller in a diagram of its own, just after a grasp skill lifted the nut (its state
    set so; the stand-in's controller, which does not check the fingers, since no nut is really
    in them): the place skill moves the arm above the world-frame target, lowers the tcp to where
    the held nut's origin would be at it, opens and retreats, and the hierarchy believes the nut
    where it let go; the demonstrated order is through, so the arm stays where it retreated."""
    from conftest import hierarchy_in_a_diagram, nut_place_library
    from hmlfd.motion import primitives as motion
    from hmlfd.replay.skill_kit import DONE, PLACE_PHASES, SKILL, SKILL_PHASES

    target = [0.45, 0.15, 0.02]
    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library", target)
    X_lifted = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.55, 0.40, 0.22])
    rig = hierarchy_in_a_diagram(scenario, library, X_lifted, 0.0, controller="fixed")
    diagram, context, station, switch, kin, q_lifted = rig.diagram, rig.context, rig.station, rig.controller, \
        rig.kinematics, rig.q
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    switch_context = switch.GetMyMutableContextFromRoot(context)
    hang = 0.03
    lifted = dataclasses.replace(switch.state(switch_context), mode=SKILL, phase=len(SKILL_PHASES) - 1, place=0,
                                 started=1, segment=motion.here(q_lifted, 0.0, 0.0), X_grasp=X_lifted, hang=hang,
                                 held_offset=(0.0, 0.0))
    switch_context.get_mutable_abstract_state(0).set_value(lifted)
    phases, retreat_openings = set(), []
    for _ in range(250):
        simulator.AdvanceTo(context.get_time() + 0.1)
        phases.add(int(switch.GetOutputPort("place_phase").Eval(switch_context)[0]))
        if PLACE_PHASES[max(phases)] == "retreat" and switch.state(switch_context).mode == SKILL:
            retreat_openings.append(station.GetOutputPort("gripper").Eval(station.GetMyContextFromRoot(context))[0])
        if switch.state(switch_context).mode == DONE:
            break
    st = switch.state(switch_context)
    assert st.mode == DONE and st.held is None
    names = {PLACE_PHASES[p] for p in phases if p >= 0}
    assert names == {"transit", "lower", "open", "retreat"}, names  # a world-frame place has nothing to look at
    messages = [m for _, m in st.events]
    assert messages == ["pick 1 (nut): lifted", "place 1 (nut, world frame): skill takes over", "place 1 (nut): let go",
                        "the demonstrated order is through"], messages
    np.testing.assert_allclose(st.X_release.translation(), [target[0], target[1], target[2] + hang], atol=1e-9)
    np.testing.assert_allclose(st.beliefs.position("nut"), target, atol=1e-9)  # where it comes to rest (learned)
    # the arm let go there: its tcp ended straight above the target, the fingers opened
    station_context = station.GetMyContextFromRoot(context)
    p_now = kin.tcp_pose(station.GetOutputPort("joints").Eval(station_context)).translation()
    assert np.linalg.norm(p_now[:2] - target[:2]) < 0.01
    assert retreat_openings and min(retreat_openings) > 0.02
    simulator.AdvanceTo(context.get_time() + 1.0)  # done: the arm holds where it retreated
    p_held = kin.tcp_pose(station.GetOutputPort("joints").Eval(station_context)).translation()
    assert np.linalg.norm(p_held - p_now) < 0.005


def test_the_hierarchy_needs_place_skills_of_this_scene_in_its_library(scenario, tiny_nut_skill, tmp_path):
    from conftest import nut_place_library
    from hmlfd.replay.episode import build_replay_diagram

    with pytest.raises(HmlfdError, match="no place skills in this library; learn them with learn_places.py"):
        build_replay_diagram(scenario, "hierarchical", skills=tiny_nut_skill[0])
    library = nut_place_library(tiny_nut_skill[0], tmp_path / "library")
    skills = load_place_skills(library)
    skills.models = {"nut": "nut", "tray": "tray"}
    skills.save(library)
    with pytest.raises(HmlfdError, match=r"learned in a scene of nut \(nut\), tray \(tray\), this task's has cup"):
        build_replay_diagram(scenario, "hierarchical", skills=library)


def test_where_the_gpn_proposes_nothing_the_grasp_skill_takes_the_located_axis(scenario, tiny_nut_skill, tmp_path):
    """The fallback grasp of a round object: from the rendered wrist depth image of a nut on the
    table seen from search height, the grasp straight down across the nut's located axis at its
    grasp points' height (12 mm), the tcp's yaw kept."""
    from conftest import nut_place_library, station_with_arm_over
    from hmlfd.replay.grasp_executor import located_grasp
    from hmlfd.replay.hierarchy import hierarchical_controller
    from hmlfd.replay.wrist_depth import support_height

    cfg = scenario.hierarchy
    nut = [0.56, 0.38, 0.0]
    X_tcp = RigidTransform(RotationMatrix.MakeZRotation(0.3) @ RotationMatrix.MakeXRotation(np.pi),
                           [nut[0] + 0.06, nut[1] - 0.05, cfg.search_height])
    rig = station_with_arm_over(scenario, X_tcp, {"nut": RigidTransform(nut), "cup": RigidTransform([0.75, 0.0, 0.0])})
    switch = hierarchical_controller(nut_place_library(tiny_nut_skill[0], tmp_path / "library"), cfg, rig.kinematics,
                                     rig.camera, scenario.station.gripper.max_opening)
    points = rig.points()
    floor = support_height(points, cfg.support_bin)
    X = located_grasp(switch.kit, points, "nut", X_tcp, floor, cfg.search_reach)
    assert X is not None
    np.testing.assert_allclose(X.translation(), [nut[0], nut[1], 0.012], atol=0.005)
    np.testing.assert_allclose(X.rotation().matrix(), X_tcp.rotation().matrix(), atol=1e-9)


def test_the_task_controller_decides_from_the_perceived_state_not_a_count(three_demos):
    """The decisions learned from three task 2 demonstrations, asked about states the hierarchy
    can believe it is in: after each place the next pick; the cup lost on the way to the box, or
    the nut no longer in the cup, the pick that puts it back; a place whose preconditions are
    gone, set down; everything in place, done."""
    from hmlfd.replay.task_controller import SET_DOWN, Beliefs, decide, preconditions

    skills = learn_places([three_demos])
    box, start = np.array(skills.places[0].offset), np.array(skills.start["cup"])
    nothing = Beliefs()
    cup_in_box = nothing.at("cup", box - [0, 0, skills.places[0].offset[2] - skills.places[0].settled[2]])
    nut_in_cup = cup_in_box.put_in("nut", "cup", skills.places[1].settled)
    assert decide(skills, nothing, None) == "pick 0"
    assert decide(skills, nothing, "cup") == "place 0"
    assert decide(skills, cup_in_box, None) == "pick 1"
    assert decide(skills, cup_in_box, "nut") == "place 1"
    assert decide(skills, nut_in_cup, None) == "pick 2"
    assert decide(skills, nut_in_cup, "cup") == "place 2"
    on_table = nut_in_cup.at("cup", skills.places[2].settled)
    assert decide(skills, on_table, None) == "done"
    # the nut dropped on the way to the cup (where it fell is unknown): pick it again
    assert decide(skills, cup_in_box.at("nut", None), None) == "pick 1"
    # the nut taken out of the cup after it was placed: pick it again, not the cup
    assert decide(skills, nut_in_cup.at("nut", start + [0.0, 0.4, 0.0]), None) == "pick 1"
    # the cup moved back out of the box while the nut is carried: the nut may not go into it
    # there (in every demonstration the cup stood in the box then), so it is set down, and the
    # cup goes back into the box first
    assert preconditions(skills)["place 1"] == {0}
    cup_back = nothing.at("cup", start)
    assert decide(skills, cup_back, "nut") == SET_DOWN
    assert decide(skills, cup_back.at("nut", start + [0.0, 0.4, 0.0]), None) == "pick 0"
    # the cup carried onto the table without the nut (taken out of it on the way): not done
    assert decide(skills, on_table.at("nut", None), None) != "done"
