"""The object memory: what it keeps of a sighting, what it ignores, and that the Drake system
reads, tick by tick, what training computes over a recording."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource, ZeroOrderHold
from pydrake.trajectories import PiecewisePolynomial

from hmlfd.errors import HmlfdError
from hmlfd.learning.encoder import FEATURES
from hmlfd.learning.object_memory import MIN_LOGIT, PROCESS_STD_M, ObjectMemory, ObjectMemorySystem
from hmlfd.world.geometry import left_camera_in_tcp
from hmlfd.learning.recurrent import RecurrentConfig

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # wxyz: the tcp turned half about x, its z axis down


@pytest.fixture(scope="module")
def memory(scenario):
    X_TcpCamera, tan = left_camera_in_tcp(scenario)
    prior = [[0.65, 0.0, 0.0], [0.55, 0.4, 0.0]]
    return ObjectMemory(prior, [0.08, 0.06], X_TcpCamera.GetAsMatrix4(), tan)


def sighting(memory, ee, world_points, logits):
    """The head's located row for objects at `world_points` seen from tcp pose `ee`."""
    R = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], float) if np.allclose(ee[3:], DOWN) else None
    assert R is not None
    in_tcp = (np.asarray(world_points, float) - ee[:3]) @ R
    return np.concatenate([in_tcp.ravel(), logits])


def test_a_near_sighting_is_kept_and_followed_from_the_moving_tcp(memory):
    above_cup = np.array([0.62, 0.02, 0.1, *DOWN])
    seen = sighting(memory, above_cup, [[0.62, 0.05, 0.0], [0.55, 0.4, 0.0]], [8.0, -9.0])
    state, out = memory.step(memory.initial(), seen, above_cup)
    np.testing.assert_allclose(state[:3], [0.62, 0.05, 0.0], atol=0.002)  # 0.2 cm noise against an 8 cm prior
    np.testing.assert_allclose(state[3:6], [0.55, 0.4, 0.0])  # the nut, not seen: still its prior
    # the arm moves away and the cup leaves the view: the memory holds it where it was
    elsewhere = np.array([0.4, -0.3, 0.4, *DOWN])
    blind = np.concatenate([np.zeros(6), [-12.0, -12.0]])
    state, out = memory.step(state, blind, elsewhere)
    np.testing.assert_allclose(state[:3], [0.62, 0.05, 0.0], atol=0.002)
    expected = sighting(memory, elsewhere, [state[:3], [0.55, 0.4, 0.0]], [-12.0, -12.0])
    np.testing.assert_allclose(out, expected, atol=1e-9)
    assert state[6] > 0.01 ** 2  # its variance grew with the tick


def test_doubtful_and_impossible_sightings_are_ignored(memory):
    ee = np.array([0.62, 0.02, 0.1, *DOWN])
    doubtful = sighting(memory, ee, [[0.62, 0.05, 0.0], [0.5, 0.35, 0.0]], [MIN_LOGIT - 0.5, MIN_LOGIT - 0.5])
    state, _ = memory.step(memory.initial(), doubtful, ee)
    np.testing.assert_allclose(state[:6], memory.initial()[:6])
    behind = sighting(memory, ee, [[0.62, 0.05, 0.6], [2.0, 0.02, 0.0]], [9.0, 9.0])  # above the camera; far out of the frustum
    state, _ = memory.step(memory.initial(), behind, ee)
    np.testing.assert_allclose(state[:6], memory.initial()[:6])


def test_a_sighting_where_the_object_cannot_be_is_ignored_and_a_carried_one_is_followed(memory):
    """The gate: the head placing the nut on the cup in the box, 80 cm from where the nut lies,
    leaves the nut where it was; the cup carried 5 cm a tick under the gripper stays tracked."""
    ee = np.array([0.55, 0.4, 0.15, *DOWN])
    nut = [0.57, 0.42, 0.0]
    state, _ = memory.step(memory.initial(), sighting(memory, ee, [[0.65, 0.0, 0.0], nut], [-9.0, 9.0]), ee)
    np.testing.assert_allclose(state[3:6], nut, atol=0.002)
    over_the_box = np.array([0.62, -0.45, 0.15, *DOWN])
    state, _ = memory.step(state, sighting(memory, over_the_box, [[0.65, 0.0, 0.0], [0.63, -0.45, 0.01]],
                                           [-9.0, 9.0]), over_the_box)
    np.testing.assert_allclose(state[3:6], nut, atol=0.002)  # not pulled to the box
    state = memory.initial()
    for t in range(12):  # the cup lifted and carried, seen 8 cm below the tcp at every tick
        ee = np.array([0.62 - 0.05 * t, 0.05 - 0.02 * t, 0.1, *DOWN])
        cup = ee[:3] - [0.0, 0.0, 0.08]
        state, out = memory.step(state, sighting(memory, ee, [cup, nut], [9.0, -9.0]), ee)
        np.testing.assert_allclose(state[:3], cup, atol=0.005, err_msg=f"tick {t}")


def test_a_far_sighting_moves_it_part_of_the_way(memory):
    ee = np.array([0.3, 0.2, 0.4, *DOWN])  # the nut 0.54 m from the camera
    nut = [0.45, 0.3, 0.0]
    row = sighting(memory, ee, [[0.65, 0.0, 0.0], nut], [-9.0, 9.0])
    state, _ = memory.step(memory.initial(), row, ee)
    moved = np.linalg.norm(state[3:6] - [0.55, 0.4, 0.0])
    assert 0.2 * 0.141 < moved < 0.9 * 0.141  # 14 cm from the prior: neither kept nor ignored


def test_the_system_reads_at_each_tick_what_training_computes(memory):
    rng = np.random.default_rng(3)
    ticks, period = 30, 0.1
    ee = np.tile([0.6, 0.1, 0.3, *DOWN], (ticks, 1))
    ee[:, 0] += np.linspace(0.0, -0.3, ticks)
    ee[:, 2] += np.linspace(0.0, 0.25, ticks)
    cup, nut = np.array([0.62, 0.05, 0.0]), np.array([0.5, 0.38, 0.0])
    located = np.stack([sighting(memory, e, [cup + rng.normal(0, 0.01, 3), nut + rng.normal(0, 0.01, 3)],
                                 [9.0 if t < 12 else -9.0, 9.0 if t % 3 else -9.0]) for t, e in enumerate(ee)])
    expected = memory.remember(located, ee)
    features = np.concatenate([rng.normal(size=(ticks, FEATURES)), located], axis=1)
    times = period * np.arange(ticks + 1)
    builder = DiagramBuilder()

    def source(rows):
        held = PiecewisePolynomial.ZeroOrderHold(times, np.concatenate([rows, rows[-1:]]).T)
        return builder.AddSystem(TrajectorySource(held))

    system = builder.AddSystem(ObjectMemorySystem(memory, period))
    builder.Connect(source(features).get_output_port(), system.GetInputPort("features"))
    builder.Connect(source(ee).get_output_port(), system.GetInputPort("ee_pose"))
    sampled = builder.AddSystem(ZeroOrderHold(period, FEATURES + 8))  # reads as a 10 Hz controller does
    builder.Connect(system.GetOutputPort("features"), sampled.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = sampled.GetMyContextFromRoot(simulator.get_context())
    for t in range(ticks):
        simulator.AdvanceTo(t * period + period / 2)
        row = sampled.get_output_port().Eval(context)
        np.testing.assert_allclose(row[:FEATURES], features[t, :FEATURES])
        np.testing.assert_allclose(row[FEATURES:], expected[t], atol=1e-9, err_msg=f"tick {t}")


def test_a_memory_of_the_wrong_size_is_refused():
    with pytest.raises(HmlfdError, match="10 numbers for 2 located"):
        RecurrentConfig(observation="vision", located=2, camera=tuple(np.eye(4).ravel()), memory=(0.0,) * 5).check_sources()
    with pytest.raises(HmlfdError, match="4 n \\+ 2 numbers"):
        ObjectMemory.from_vector((0.0,) * 7, np.eye(4))


def test_the_process_std_travels_in_the_bundle_and_sets_the_drift(memory, scenario):
    X = left_camera_in_tcp(scenario)[0].GetAsMatrix4()
    slow = ObjectMemory.from_vector((*memory.to_vector()[:-1], 0.002), X)
    assert slow.process_std == 0.002 and ObjectMemory.from_vector(slow.to_vector(), X).to_vector() == slow.to_vector()
    older = ObjectMemory.from_vector(memory.to_vector()[:-1], X)  # a bundle from before the process std
    assert older.process_std == PROCESS_STD_M == memory.process_std
    ee = np.array([0.3, -0.3, 0.5, *DOWN])
    blind = sighting(memory, ee, [[0.65, 0.0, 0.0], [0.55, 0.4, 0.0]], [-12.0, -12.0])
    for m in (memory, slow):  # ten ticks unseen, far from the tcp: the variance grows by 10 std^2
        state = m.initial()
        for _ in range(10):
            state, _ = m.step(state, blind, ee)
        np.testing.assert_allclose(state[6:8], m.prior_std ** 2 + 10 * m.process_std ** 2)
