"""Perturbations of a closed-loop episode (evaluate_policy.py --perturb NAME): the world changed
under the robot once, at a moment drawn from the episode's seed, the same draw for every mode.

- `take_held`: during a carry (of one of the task's picks, drawn per episode; not one whose place
  is `onto: table`, which setting it down would do), 0.3-2.0 s (drawn) after that pick passed,
  the held object is taken out of the gripper and set down upright at a free spot of its start
  region; whatever lies in it moves along.
- `move_back`: 0-3 s (drawn) after one of the task's places passed (drawn among all but the last,
  which ends the task), its object is moved back to a free spot of its start region with whatever
  lies in it, at the first moment no gripper holds it.

The `Perturber` watches the task monitor's scores and the true poses (the judge's side: it feeds
nothing to the controller) and moves the bodies in the plant's context between two
simulator advances.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialVelocity

from hmlfd.errors import HmlfdError
from hmlfd.world.models import task_body
from hmlfd.world.predicates import held
from hmlfd.world.task import PICK, PLACE, TABLE, Task, load_shape

PERTURBATIONS = ("take_held", "move_back")
PERTURB_STREAM = 7  # the episode seed's random stream of the perturbation (0, 1: world, teacher)
CLEARANCE = 0.02  # m between the spot an object is set down at and anything else on the table
SPOT_TRIES = 200


def check_perturbation(name: str | None) -> str | None:
    if name is not None and name not in PERTURBATIONS:
        raise HmlfdError(f"--perturb: unknown perturbation {name!r} (choose from {', '.join(PERTURBATIONS)})")
    return name


@dataclass
class PerturbationRecord:
    time: float
    message: str


class Perturber:
    """One episode's perturbation `name`: `due(t)` says when (cheap), `apply(root_context)`
    moves the bodies; `record` says what was done, or None."""

    def __init__(self, name: str, task: Task, plant, monitor, root_context, seed: int):
        self.name, self.task, self.plant, self.monitor = check_perturbation(name), task, plant, monitor
        self._monitor_context = monitor.GetMyContextFromRoot(root_context)
        self._scores = monitor.GetOutputPort("step_success")
        self.rng = np.random.default_rng([seed, PERTURB_STREAM])
        kind = PICK if name == "take_held" else PLACE
        steps = [k for k, s in enumerate(task.steps) if s.kind == kind]
        if kind == PICK:  # setting the object down on the table would do a place onto it
            steps = [k for k in steps if not _placed_onto_table(task, k)]
        else:
            steps = steps[:-1]
        if not steps:
            raise HmlfdError(f"--perturb {name}: task {task.name} has no step to perturb")
        self.step = int(self.rng.choice(steps))
        self.delay = float(self.rng.uniform(0.3, 2.0) if kind == PICK else self.rng.uniform(0.0, 3.0))
        self.object = task.steps[self.step].object
        self._passed_at = None
        self.record: PerturbationRecord | None = None

    def due(self, t: float) -> bool:
        if self.record is not None:
            return False
        if self._passed_at is None:
            if self._scores.Eval(self._monitor_context)[self.step] != 1:
                return False
            self._passed_at = t
        if t < self._passed_at + self.delay:
            return False
        poses = self.monitor.poses(self._monitor_context)
        in_gripper = held(poses[self.object], poses["tcp"], 0.0, self.task)
        return in_gripper if self.name == "take_held" else not in_gripper

    def apply(self, root_context) -> bool:
        """Moves the bodies if the perturbation is due (the simulator stopped for it), and says so;
        False where it stopped for another reason."""
        if self.record is not None or not self.due(root_context.get_time()):
            return False
        plant = self.plant
        plant_context = plant.GetMyMutableContextFromRoot(root_context)
        poses = self.monitor.poses(self._monitor_context)
        X_old = poses[self.object]
        along = [n for n in self.task.object_names if n != self.object and _lies_in(self.task, self.object, X_old, poses[n])]
        spot = self._free_spot(poses, along)
        X_new = RigidTransform(RotationMatrix.MakeZRotation(spot[2]), [spot[0], spot[1], 0.0])
        for name in (self.object, *along):
            body = task_body(plant, name)
            X = X_new if name == self.object else X_new @ X_old.inverse() @ poses[name]
            plant.SetFreeBodyPose(plant_context, body, X)
            plant.SetFreeBodySpatialVelocity(plant_context, body, SpatialVelocity.Zero())
        what = self.object + (f" with the {', '.join(along)} in it" if along else "")
        verb = "taken out of the gripper" if self.name == "take_held" else "moved back"
        self.record = PerturbationRecord(round(root_context.get_time(), 2), f"{self.name}: the {what} {verb}, set "
                                         f"down at {np.round(spot[:2], 3).tolist()} (step {self.step + 1} passed "
                                         f"{self.delay:.1f} s before)")
        return True

    def _free_spot(self, poses: dict, along: list) -> np.ndarray:
        """(x, y, yaw) in the object's start region, clear of every other object and landmark and
        of the tcp's column."""
        obj = next(o for o in self.task.objects if o.name == self.object)
        radius = load_shape(obj.model).outline.extent
        others = [(poses[n].translation()[:2], load_shape(self.task.model_of(n)).outline.extent)
                  for n in self.task.object_names if n != self.object and n not in along]
        others += [(poses[lm.name].translation()[:2], load_shape(lm.model).outline.extent * np.sqrt(2))
                   for lm in self.task.landmarks]
        others.append((poses["tcp"].translation()[:2], 0.06))
        low, high = np.asarray(obj.region.low), np.asarray(obj.region.high)
        yaw = np.radians(self.rng.uniform(*obj.yaw_deg))
        for _ in range(SPOT_TRIES):
            xy = self.rng.uniform(low, high)
            if all(np.linalg.norm(xy - p) > radius + r + CLEARANCE for p, r in others):
                return np.array([xy[0], xy[1], yaw])
        return np.array([*self.rng.uniform(low, high), yaw])  # a crowded region: somewhere in it


def _placed_onto_table(task: Task, pick: int) -> bool:
    """Whether the place that follows step `pick` sets its object onto the table."""
    place = next((s for s in task.steps[pick + 1:] if s.kind == PLACE and s.place == task.steps[pick].pick), None)
    return place is not None and place.onto == TABLE


def _lies_in(task: Task, container: str, X_container: RigidTransform, X_other: RigidTransform) -> bool:
    """Whether the object at X_other lies inside `container` (within its opening, below its rim)."""
    shape = load_shape(task.model_of(container))
    if shape.opening is None:
        return False
    p = X_container.inverse() @ X_other.translation()
    return bool(shape.opening.contains(p) and -0.01 < p[2] < shape.height)
