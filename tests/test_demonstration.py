"""The scripted demonstrator in the real physics: a full task 2 episode, its predicates, its
smoothness, and the injected randomness."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform

from hmlfd.kinematics.ur10_ik import VELOCITY_LIMITS
from hmlfd.world.episodes import sample_episode
from hmlfd.recording.episode import build_record_diagram, run_episode
from hmlfd.world.predicates import relation_holds, step_passed

NUM_STEPS = 6  # task 2's


@pytest.fixture(scope="module")
def record_diagram(scenario):
    return build_record_diagram(scenario)


CUP_SHIFT = (0.02, -0.015)  # m; the full episode below's cup is knocked once the nut is in it (container_shift)


@pytest.fixture(scope="module")
def full_episode(record_diagram, scenario):
    return run_episode(record_diagram, dataclasses.replace(sample_episode(scenario, 5), container_shift=CUP_SHIFT))


def test_full_demonstration_passes_all_six_steps(full_episode):
    r = full_episode
    assert r.message == "ok"
    assert r.success and r.step_success.tolist() == [1] * NUM_STEPS
    steps = np.round(r.data["step_index"][:, 0]).astype(int)
    assert set(range(NUM_STEPS)) <= set(steps.tolist())  # every step was recorded
    assert np.all(np.diff(steps) >= 0)


def test_the_monitors_predicate_mode_passes_every_step_of_the_teachers_episode(scenario):
    """The monitor as it judges every learned episode, with no step index to follow: beside the
    teacher's own monitor, in the teacher's real episode, it passes all six steps in order, each
    the moment its predicate holds; cut off after the cup is in the box, it has passed exactly
    steps 1 and 2."""
    from pydrake.systems.framework import DiagramBuilder

    from hmlfd.recording.episode import RecordDiagram, add_recorder, add_task_monitor, add_teacher
    from hmlfd.world.station import build_station

    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    teacher = add_teacher(builder, station, scenario)
    builder.Connect(teacher.GetOutputPort("driven_joint_command"), station.GetInputPort("joint_command"))
    builder.Connect(teacher.GetOutputPort("gripper_command"), station.GetInputPort("gripper_command"))
    recorder = add_recorder(builder, station, teacher, scenario)
    indexed = add_task_monitor(builder, station, scenario)
    builder.Connect(teacher.GetOutputPort("step_index"), indexed.GetInputPort("step_index"))
    by_predicate = add_task_monitor(builder, station, scenario, name="predicate_monitor")
    rd = RecordDiagram(scenario, builder.Build(), station, teacher, recorder, by_predicate)
    spec = sample_episode(scenario, 11)
    whole = run_episode(rd, spec)
    assert whole.message == "ok" and whole.step_success.tolist() == [1] * NUM_STEPS
    steps = np.round(whole.data["step_index"][:, 0]).astype(int)
    cut = float(whole.data["time"][np.argmax(steps >= 2), 0])  # the teacher starts picking the nut
    partial = run_episode(rd, spec, until=cut + 0.5)
    assert partial.step_success.tolist() == [1, 1, -1, -1, -1, -1] and not partial.success


def test_a_cup_shift_moves_the_cup_with_the_nut_once_and_step_5_picks_it_where_it_went(full_episode):
    d = full_episode.data
    cup, nut = d["object_poses"][:, 0:3], d["object_poses"][:, 7:10]
    steps = np.round(d["step_index"][:, 0]).astype(int)
    in_box = np.flatnonzero((steps == 2) | (steps == 3))  # the cup stands in the box, nobody holds it
    jump = np.diff(cup[in_box, :2], axis=0)
    k = int(np.argmax(np.linalg.norm(jump, axis=1)))
    assert np.allclose(jump[k], CUP_SHIFT, atol=0.004)  # one jump, of the shift, at one sample
    assert np.allclose(np.delete(jump, k, axis=0), 0.0, atol=0.004)
    k = in_box[k]
    assert np.allclose(nut[k + 1, :2] - nut[k, :2], CUP_SHIFT, atol=0.004)  # the nut went with it
    assert steps[k] == 3 and steps[k + 1] == 3  # while step 4 lets go of the nut
    # the pick of step 5 went to the shifted cup: the demonstration passes all six steps
    assert full_episode.success


def test_a_cup_shift_that_would_hit_the_box_wall_is_mirrored(record_diagram, scenario):
    from hmlfd.recording.episode import kept_inside
    from hmlfd.world.station import station_handles

    plant = station_handles(record_diagram.station, scenario).plant
    context = plant.CreateDefaultContext()
    X_WBox = plant.EvalBodyPoseInWorld(context, plant.GetBodyByName("box"))
    near_the_wall = X_WBox @ np.array([0.05, 0.0, 0.01])  # 5 cm from the centre in the box's x; 1.25 cm from the wall
    plant.SetFreeBodyPose(context, plant.GetBodyByName("cup"), RigidTransform(near_the_wall))
    R = X_WBox.rotation()
    shift = kept_inside(plant, context, scenario.task, "cup", R @ np.array([0.03, 0.01, 0.0]))
    assert np.allclose(R.inverse() @ shift, [-0.03, 0.01, 0.0])  # away from the wall in x, as drawn in y
    shift = kept_inside(plant, context, scenario.task, "cup", R @ np.array([-0.03, 0.01, 0.0]))
    assert np.allclose(R.inverse() @ shift, [-0.03, 0.01, 0.0])


def test_recording_rate_and_shapes(full_episode, scenario):
    d = full_episode.data
    t = d["time"][:, 0]
    assert np.allclose(np.diff(t), 1.0 / scenario.recorder.rate_hz)
    n = len(t)
    assert d["rgb_left"].shape == (n, 128, 128, 3) and d["rgb_left"].dtype == np.uint8
    assert d["depth"].shape == (n, 128, 128, 1) and d["depth"].dtype == np.float32
    assert d["ee_pose"].shape == (n, 7) and d["joints"].shape == (n, 6) and d["gripper"].shape == (n, 1)
    assert np.all(np.isfinite(d["depth"]))


def test_joint_motion_is_smooth_and_within_velocity_limits(full_episode, scenario):
    d = full_episode.data
    dt = 1.0 / scenario.recorder.rate_hz
    v_cmd = np.diff(d["joint_command"], axis=0) / dt
    assert np.all(np.abs(v_cmd) <= VELOCITY_LIMITS)
    v = np.diff(d["joints"], axis=0) / dt
    assert np.all(np.abs(v) <= VELOCITY_LIMITS)
    a_cmd = np.diff(v_cmd, axis=0) / dt
    assert np.abs(a_cmd).max() < 5.0  # rad/s^2: minimum-jerk segments, no jumps


def test_same_objects_different_teacher_randomness_differ(record_diagram, scenario):
    spec = sample_episode(scenario, 11)
    other = dataclasses.replace(spec, demo_seed=12, joint_limit_set=1 - spec.joint_limit_set,
                                approach_height=spec.approach_height + 0.03)
    a = run_episode(record_diagram, spec, until=6.0).data["joints"]
    b = run_episode(record_diagram, other, until=6.0).data["joints"]
    again = run_episode(record_diagram, spec, until=6.0).data["joints"]
    assert np.array_equal(a, again)  # same spec, same trajectory
    n = min(len(a), len(b))
    assert np.abs(a[:n] - b[:n]).max() > 0.1


def test_episode_sampling_covers_the_thesis_regions(scenario):
    specs = [sample_episode(scenario, s) for s in range(300)]
    cup = np.array([s.object_poses[0] for s in specs])
    nut = np.array([s.object_poses[1] for s in specs])
    place = np.array([s.place_targets[5] for s in specs])
    box_spot = np.array([s.place_targets[1] for s in specs])
    assert np.abs(box_spot).max() <= 0.015 and np.ptp(box_spot) > 0.025  # the box step's jitter, from the task file
    assert np.ptp(cup[:, 0]) > 0.28 and np.ptp(cup[:, 1]) > 0.28 and np.ptp(cup[:, 2]) > 5.5
    assert np.ptp(nut[:, 0]) > 0.18 and np.ptp(nut[:, 1]) > 0.18
    assert np.ptp(place[:, 0]) > 0.18 and np.ptp(place[:, 1]) > 0.18
    assert sample_episode(scenario, 7) == sample_episode(scenario, 7)
    assert len({s.joint_limit_set for s in specs}) == len(scenario.demonstrator.joint_limit_sets)


def test_predicates_reject_wrong_worlds(scenario):
    task = scenario.task

    def world(cup, nut, tcp=RigidTransform([0.0, 0.0, 1.0])):
        return {"cup": cup, "nut": nut, "box": RigidTransform([0.6, -0.5, 0.0]), "tcp": tcp}

    cup_in_box = RigidTransform([0.6, -0.5, 0.01])
    nut_in = RigidTransform([0.6, -0.5, 0.02])
    ok = world(cup_in_box, nut_in)
    assert step_passed(task, 1, ok) and relation_holds(task, task.steps[3], ok) and step_passed(task, 3, ok)
    tipped = world(RigidTransform(RigidTransform().rotation().MakeXRotation(0.6), [0.6, -0.5, 0.01]), nut_in)
    assert not step_passed(task, 1, tipped)
    assert not step_passed(task, 3, world(cup_in_box, RigidTransform([0.7, -0.5, 0.0])))
    # an earlier place whose object was not picked since must still hold: the nut in a tipped cup
    assert relation_holds(task, task.steps[3], tipped) and not step_passed(task, 3, tipped)
    assert not step_passed(task, 5, world(RigidTransform([0.6, -0.5, 0.0]), nut_in))  # on the table, in the box's area
    assert not step_passed(task, 0, ok)  # the cup is not in the gripper
    # the thresholds are the task's: a cup held 6 cm from the tcp is picked under the default
    # held_distance (8 cm), not under 5 cm; one 4 cm up is not lifted, unless lifted_height is 3 cm
    held_cup = world(RigidTransform([0.3, 0.0, 0.10]), nut_in, RigidTransform([0.3, 0.0, 0.16]))
    assert step_passed(task, 0, held_cup)
    assert not step_passed(dataclasses.replace(task, held_distance=0.05), 0, held_cup)
    low_cup = world(RigidTransform([0.3, 0.0, 0.04]), nut_in, RigidTransform([0.3, 0.0, 0.09]))
    assert not step_passed(task, 0, low_cup) and step_passed(dataclasses.replace(task, lifted_height=0.03), 0, low_cup)
    # the cup with the nut is picked when lifted off the box's floor with the nut still in it
    lifted_from_box = world(RigidTransform([0.6, -0.5, 0.08]), RigidTransform([0.6, -0.5, 0.09]),
                            RigidTransform([0.6, -0.5, 0.14]))
    assert step_passed(task, 4, lifted_from_box)
    assert not step_passed(task, 4, world(RigidTransform([0.6, -0.5, 0.08]), RigidTransform([0.7, -0.5, 0.0]),
                                         RigidTransform([0.6, -0.5, 0.14])))


def test_command_noise_drives_the_arm_off_plan_and_records_the_plan(record_diagram, scenario):
    """DART-style perturbation: the arm follows plan + noise in free space, the data keeps the plan."""
    from hmlfd.recording.dart import perturbation

    noisy_scenario = dataclasses.replace(
        scenario, demonstrator=dataclasses.replace(scenario.demonstrator, command_noise=0.05))
    noisy = build_record_diagram(noisy_scenario)
    spec = sample_episode(scenario, 7)
    clean, perturbed = (run_episode(rd, spec, until=2.0) for rd in (record_diagram, noisy))
    # the same plan is recorded ...
    assert np.allclose(clean.data["joint_command"], perturbed.data["joint_command"], atol=1e-9)
    # ... while the arm went elsewhere
    off = np.abs(clean.data["joints"] - perturbed.data["joints"]).max()
    assert 0.01 < off < 0.3, off
    # the perturbation is smooth, zero-mean, unit std per joint, and the same for the same seed
    t = np.linspace(0, 60, 6001)
    signal = np.array([perturbation(3, ti) for ti in t])
    assert np.allclose(signal, np.array([perturbation(3, ti) for ti in t]))
    assert np.all(np.abs(signal.mean(axis=0)) < 0.35) and np.all(np.abs(signal.std(axis=0) - 1) < 0.35)
    assert np.abs(np.diff(signal, axis=0)).max() < 0.1  # 10 ms steps: no jumps


def test_record_teacher_flags(tmp_path):
    from conftest import run_in_process

    proc = run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path / "d.h5",
                      "--joint-limit-set", "sideways")
    assert proc.returncode == 2 and "sideways" in proc.stderr and "wrist_down" in proc.stderr
    proc = run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path / "d.h5",
                          "--container-shift", "-0.01")
    assert proc.returncode == 2 and "--container-shift" in proc.stderr
    assert not (tmp_path / "d.h5").exists()
    proc = run_in_process("record_demonstrations.py", "--num-demos", 1, "--out", tmp_path / "d.h5", "--command-noise", "nan")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
