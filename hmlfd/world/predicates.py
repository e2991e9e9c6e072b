"""Task 2 predicates, computed from plant state (body poses), and the TaskMonitor system that
scores each of the six steps the moment the demonstrator (or a policy) finishes it."""

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from hmlfd.world.models import located_at
from hmlfd.world.scenario import TaskConfig, cup_room_in_box

STEP_NAMES = (
    "pick_cup",
    "place_cup_in_box",
    "pick_nut",
    "drop_nut_in_cup",
    "pick_cup_with_nut",
    "place_cup_on_table",
)
NUM_STEPS = len(STEP_NAMES)


@dataclass
class TaskPoses:
    cup: RigidTransform
    nut: RigidTransform
    box: RigidTransform
    tcp: RigidTransform


def object_positions(plant, plant_context, task: TaskConfig) -> dict:
    """Where the task's objects are now: name -> xyz (m, rounded to mm)."""
    names = {"cup": task.cup_model, "nut": task.nut_model}
    return {k: [round(float(v), 3) for v in plant.EvalBodyPoseInWorld(plant_context, plant.GetBodyByName(n)).translation()]
            for k, n in names.items()}


def is_upright(X_WO: RigidTransform, tolerance_deg: float) -> bool:
    z = X_WO.rotation().matrix()[:, 2]
    return float(z[2]) >= np.cos(np.radians(tolerance_deg))


def held(X_WO: RigidTransform, X_WTcp: RigidTransform, min_height: float, task: TaskConfig) -> bool:
    near = np.linalg.norm(X_WO.translation() - X_WTcp.translation()) < task.held_distance
    return near and X_WO.translation()[2] > min_height


def cup_in_box(p: TaskPoses, task: TaskConfig) -> bool:
    p_B = p.box.inverse() @ p.cup.translation()
    inside = np.all(np.abs(p_B[:2]) < cup_room_in_box(task, clearance=-0.005))  # 5 mm of slack for contact
    on_floor = abs(p_B[2] - task.box_floor_height) < task.resting_tolerance
    return bool(inside and on_floor and is_upright(p.cup, task.upright_tolerance_deg))


def nut_in_cup(p: TaskPoses, task: TaskConfig) -> bool:
    nut_centre = p.nut @ located_at(task.nut_model)
    p_C = (p.cup.inverse() @ nut_centre).ravel()
    return bool(np.hypot(p_C[0], p_C[1]) < task.cup_inner_radius and 0.0 < p_C[2] < task.cup_height)


def cup_on_table_outside_box(p: TaskPoses, task: TaskConfig) -> bool:
    p_B = p.box.inverse() @ p.cup.translation()
    outside = np.any(np.abs(p_B[:2]) > task.box_outer_half_size + task.cup_outer_radius)
    on_table = abs(p.cup.translation()[2]) < task.resting_tolerance
    return bool(outside and on_table and is_upright(p.cup, task.upright_tolerance_deg))


def step_passed(step: int, p: TaskPoses, task: TaskConfig) -> bool:
    """Whether step `step` (0-based, see STEP_NAMES) holds in the world `p`."""
    if step == 0:
        return held(p.cup, p.tcp, task.lifted_height, task)
    if step == 1:
        return cup_in_box(p, task)
    if step == 2:
        return held(p.nut, p.tcp, task.lifted_height, task)
    if step == 3:
        return nut_in_cup(p, task)
    if step == 4:
        lifted = held(p.cup, p.tcp, p.box.translation()[2] + task.box_floor_height + task.lifted_height, task)
        return lifted and nut_in_cup(p, task)
    if step == 5:
        return cup_on_table_outside_box(p, task) and nut_in_cup(p, task)
    raise ValueError(f"no step {step}")


class TaskMonitor(LeafSystem):
    """Scores a step when `step_index` moves past it.

    Inputs: body_poses (abstract), step_index (1). Output: step_success (6): -1 not yet
    scored, 0 failed, 1 passed. The scores live in the context's discrete state.
    With step_index left unconnected (a learned policy, which announces no steps), the next
    step passes the moment its predicate holds; a step never reached stays -1.
    """

    def __init__(self, plant, task: TaskConfig, tcp_body_index, X_BTcp: RigidTransform, period: float = 0.1):
        super().__init__()
        self._task = task
        self._index = {
            "cup": int(plant.GetBodyByName(task.cup_model).index()),
            "nut": int(plant.GetBodyByName(task.nut_model).index()),
            "box": int(plant.GetBodyByName(task.box_model).index()),
            "tcp_body": int(tcp_body_index),
        }
        self._X_BTcp = X_BTcp
        self.period = period  # s: scores change only at these updates
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorInputPort("step_index", 1)
        # state: [next step to score, score of step 0..5]
        self._state = self.DeclareDiscreteState(np.concatenate([[0.0], -np.ones(NUM_STEPS)]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("step_success", NUM_STEPS, self._output, {self.discrete_state_ticket(self._state)})

    def poses(self, context) -> TaskPoses:
        X = self.get_input_port(0).Eval(context)
        i = self._index
        return TaskPoses(X[i["cup"]], X[i["nut"]], X[i["box"]], X[i["tcp_body"]] @ self._X_BTcp)

    def _reached(self, context, next_step: int) -> int:
        if self.get_input_port(1).HasValue(context):
            return int(round(self.get_input_port(1).Eval(context)[0]))
        if next_step < NUM_STEPS and step_passed(next_step, self.poses(context), self._task):
            return next_step + 1
        return next_step

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value().copy()
        next_step = int(x[0])
        reached = self._reached(context, next_step)
        if reached > next_step:
            poses = self.poses(context)
            for step in range(next_step, min(reached, NUM_STEPS)):
                x[1 + step] = 1.0 if step_passed(step, poses, self._task) else 0.0
            x[0] = reached
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)

    def final_scores(self, context) -> np.ndarray:
        """The scores with any step that the step index has passed but no update has scored
        yet scored now (the simulation may stop between two updates)."""
        x = context.get_discrete_state(self._state).get_value()
        scores = x[1:].astype(int)
        reached = self._reached(context, int(x[0]))
        if reached > int(x[0]):
            poses = self.poses(context)
            for step in range(int(x[0]), min(reached, NUM_STEPS)):
                scores[step] = int(step_passed(step, poses, self._task))
        return scores

    def _output(self, context, output: BasicVector):
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[1:])
