"""The task's predicates, computed from plant state (body poses) and the task file, and the
TaskMonitor system that scores each step the moment the teacher (or a policy) finishes it.

A pick holds when the object is in the gripper and lifted above what it rests on, with whatever
stands in it (the nut in the cup) still there. A place holds when its relation holds (`into` a
target: inside its opening, upright on its floor, or anywhere inside for a drop; `onto: table`:
upright on the table, clear of every landmark) and every earlier place whose object has not been
picked since still holds.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from hmlfd.world.models import located_at, task_body, task_body_indices
from hmlfd.world.task import PICK, TABLE, Step, Task, load_shape

CONTACT_SLACK = 0.005  # m an object placed into a target may lean into its wall and still count


def object_positions(plant, plant_context, task: Task) -> dict:
    """Where the task's objects are now: name -> xyz (m, rounded to mm)."""
    return {name: [round(float(v), 3) for v in plant.EvalBodyPoseInWorld(plant_context, task_body(plant, name)).translation()]
            for name in task.object_names}


def is_upright(X_WO: RigidTransform, tolerance_deg: float) -> bool:
    z = X_WO.rotation().matrix()[:, 2]
    return float(z[2]) >= np.cos(np.radians(tolerance_deg))


def held(X_WO: RigidTransform, X_WTcp: RigidTransform, min_height: float, task: Task) -> bool:
    near = np.linalg.norm(X_WO.translation() - X_WTcp.translation()) < task.held_distance
    return near and X_WO.translation()[2] > min_height


def relation_holds(task: Task, step: Step, poses: dict) -> bool:
    """Whether the place `step`'s relation holds in the world `poses` (name -> pose)."""
    X_O = poses[step.place]
    model = task.model_of(step.place)
    radius = load_shape(model).outline.extent
    if step.onto == TABLE:
        clear = all(load_shape(lm.model).outline.outside(poses[lm.name].inverse() @ X_O.translation(), radius)
                    for lm in task.landmarks)
        on_table = abs(X_O.translation()[2]) < task.resting_tolerance
        return bool(clear and on_table and is_upright(X_O, task.upright_tolerance_deg))
    X_T, target = poses[step.target], load_shape(task.model_of(step.target))
    if step.onto:  # standing upright on the target's top, its origin over it
        p = X_T.inverse() @ X_O.translation()
        on_top = abs(p[2] - target.height) < task.resting_tolerance
        return bool(target.outline.contains(p) and on_top and is_upright(X_O, task.upright_tolerance_deg))
    if step.drop:  # anywhere inside, at any tilt: its middle within the opening, below the rim
        p = (X_T.inverse() @ (X_O @ located_at(model))).ravel()
        return bool(target.opening.contains(p) and 0.0 < p[2] < target.height)
    p = X_T.inverse() @ X_O.translation()
    inside = target.opening.contains(p, radius - CONTACT_SLACK)
    on_floor = abs(p[2] - target.floor) < task.resting_tolerance
    return bool(inside and on_floor and is_upright(X_O, task.upright_tolerance_deg))


def support_height(task: Task, k: int, name: str, poses: dict) -> float:
    """Height (m) of the surface object `name` rests on before step k: the floor of what it was
    placed into, the top of what it was placed onto, or the table."""
    target = task.support(k, name)
    if target == TABLE:
        return 0.0
    shape = load_shape(task.model_of(target))
    on_top = task.steps[task.standing(k)[name]].onto
    return float(poses[target].translation()[2]) + (shape.height if on_top else shape.floor)


def step_passed(task: Task, k: int, poses: dict) -> bool:
    """Whether step k (0-based) holds in the world `poses` (name -> pose, and "tcp")."""
    s, standing = task.steps[k], task.standing(k)
    if s.kind == PICK:
        lifted = held(poses[s.pick], poses["tcp"], support_height(task, k, s.pick, poses) + task.lifted_height, task)
        return bool(lifted and all(relation_holds(task, task.steps[standing[c]], poses) for c in task.carried_along()[k]))
    return relation_holds(task, s, poses) and all(
        relation_holds(task, task.steps[i], poses) for name, i in standing.items() if name != s.place)


class TaskMonitor(LeafSystem):
    """Scores a step when `step_index` moves past it.

    Inputs: body_poses (abstract), step_index (1). Output: step_success (one per step of the
    task): -1 not yet scored, 0 failed, 1 passed. The scores live in the context's discrete state.
    With step_index left unconnected (a learned policy, which announces no steps), the first step
    from the next one on whose predicate holds passes, and the ones it skipped are scored failed
    (a step reached out of order is still recorded); a step never reached stays -1.
    """

    def __init__(self, plant, task: Task, tcp_body_index, X_BTcp: RigidTransform, period: float = 0.1):
        super().__init__()
        self._task = task
        self._num_steps = task.num_steps
        self._index = task_body_indices(plant, task)
        self._tcp_body = int(tcp_body_index)
        self._X_BTcp = X_BTcp
        self.period = period  # s: scores change only at these updates
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareVectorInputPort("step_index", 1)
        # state: [next step to score, score of each step]
        self._state = self.DeclareDiscreteState(np.concatenate([[0.0], -np.ones(self._num_steps)]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("step_success", self._num_steps, self._output,
                                     {self.discrete_state_ticket(self._state)})

    def poses(self, context) -> dict:
        X = self.get_input_port(0).Eval(context)
        return {**{name: X[i] for name, i in self._index.items()}, "tcp": X[self._tcp_body] @ self._X_BTcp}

    def _reached(self, context, next_step: int) -> int:
        if self.get_input_port(1).HasValue(context):
            return int(round(self.get_input_port(1).Eval(context)[0]))
        poses = self.poses(context)
        for k in range(next_step, self._num_steps):
            if step_passed(self._task, k, poses):
                return k + 1
        return next_step

    def _scored(self, x: np.ndarray, reached: int, poses: dict) -> np.ndarray:
        scores = x[1:].copy()
        for step in range(int(x[0]), min(reached, self._num_steps)):
            scores[step] = 1.0 if step_passed(self._task, step, poses) else 0.0
        return scores

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self._state).get_value().copy()
        reached = self._reached(context, int(x[0]))
        if reached > int(x[0]):
            x[1:] = self._scored(x, reached, self.poses(context))
            x[0] = reached
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)

    def final_scores(self, context) -> np.ndarray:
        """The scores with any step that the step index has passed but no update has scored
        yet scored now (the simulation may stop between two updates)."""
        x = context.get_discrete_state(self._state).get_value()
        reached = self._reached(context, int(x[0]))
        return (self._scored(x, reached, self.poses(context)) if reached > int(x[0]) else x[1:]).astype(int)

    def _output(self, context, output: BasicVector):
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[1:])
