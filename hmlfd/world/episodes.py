"""An episode's randomness, drawn from its seed: where the objects start, where a moving landmark
stands, the teacher's targets and choices (Algorithm 1's injected randomness). The teacher
records from it, and replay and evaluation draw their held-out episodes from it."""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from hmlfd.world.models import task_body
from hmlfd.world.scenario import Scenario
from hmlfd.world.task import PLACE, TABLE, Task


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything random about one demonstration. The same spec gives the same episode."""

    seed: int
    object_poses: tuple  # per task object, in the task's order: (x, y, yaw) on the table
    landmark_poses: tuple  # per landmark: (x, y, yaw)
    # per step: an `into` or `onto` place's spot, (dx, dy) from the target's middle in its frame;
    # an `onto: table` place's spot, (x, y); () for a pick or a drop
    place_targets: tuple
    joint_limit_set: int
    speed_fraction: float
    approach_height: float
    lift_height: float
    demo_seed: int  # grasp choices; differs from `seed` only when a test asks
    # (dx, dy) m the container of the task's first drop is moved with what is in it, once the drop
    # is done (DemonstratorConfig.container_shift)
    container_shift: tuple = (0.0, 0.0)


def sample_episode(scenario: Scenario, seed: int) -> EpisodeSpec:
    """Draws an episode from `seed` (numpy Generator). Object placement and the teacher's own
    randomness use separate streams, so a test can vary one and keep the other. The draws come in
    the task's order (objects, then table spots, then moving landmarks), so a task that adds a
    moving landmark to another draws everything else as that one does."""
    task, demo = scenario.task, scenario.demonstrator
    world = np.random.default_rng([seed, 0])

    def in_region(region):
        return tuple(float(v) for v in world.uniform(region.low, region.high))

    objects = tuple(in_region(o.region) + (float(world.uniform(*np.radians(o.yaw_deg))),) for o in task.objects)
    table_spots = {k: in_region(s.region) for k, s in enumerate(task.steps) if s.kind == PLACE and s.onto == TABLE}
    landmarks = []
    for lm in task.landmarks:
        dxy = world.uniform(-lm.xy_range, lm.xy_range, 2) if lm.moves else np.zeros(2)
        dyaw = world.uniform(-lm.yaw_range_deg, lm.yaw_range_deg) if lm.moves else 0.0
        landmarks.append((float(lm.xy[0] + dxy[0]), float(lm.xy[1] + dxy[1]), float(np.radians(lm.yaw_deg + dyaw))))
    teacher = np.random.default_rng([seed, 1])
    targets = []
    for k, s in enumerate(task.steps):
        if k in table_spots:
            targets.append(table_spots[k])
        elif s.kind == PLACE and not s.drop:
            targets.append(tuple(float(v) for v in teacher.uniform(-s.jitter, s.jitter, 2)))
        else:
            targets.append(())
    return EpisodeSpec(
        seed=int(seed),
        object_poses=objects,
        landmark_poses=tuple(landmarks),
        place_targets=tuple(targets),
        joint_limit_set=int(teacher.integers(len(demo.joint_limit_sets))),
        speed_fraction=float(teacher.uniform(*demo.speed_fraction)),
        approach_height=float(teacher.uniform(*demo.approach_height)),
        lift_height=float(teacher.uniform(*demo.lift_height)),
        demo_seed=int(seed),
        container_shift=_shift(teacher, demo.container_shift),
    )


def _shift(rng, size: float) -> tuple:
    """(dx, dy) of length size/2 to size in a random direction (drawn last, so that a scenario
    without a shift draws everything else as before)."""
    length, angle = rng.uniform(0.5, 1.0) * size, rng.uniform(-np.pi, np.pi)
    return (float(length * np.cos(angle)), float(length * np.sin(angle))) if size > 0 else (0.0, 0.0)


def _on_table(x, y, yaw) -> RigidTransform:
    return RigidTransform(RotationMatrix.MakeZRotation(yaw), [x, y, 0.0])


def initial_object_poses(task: Task, spec: EpisodeSpec) -> dict:
    """Where the episode's objects start: name -> pose on the table at their (x, y, yaw)."""
    return {o.name: _on_table(*p) for o, p in zip(task.objects, spec.object_poses)}


def set_episode_world(plant, plant_context, task: Task, spec: EpisodeSpec) -> None:
    """Puts the episode's objects where they start, and each moving landmark where it stands this
    episode, its free joint locked there (it stands as still as a welded one)."""
    for name, X in initial_object_poses(task, spec).items():
        plant.SetFreeBodyPose(plant_context, task_body(plant, name), X)
    for lm, pose in zip(task.landmarks, spec.landmark_poses):
        if lm.moves:
            body = task_body(plant, lm.name)
            plant.SetFreeBodyPose(plant_context, body, _on_table(*pose))
            for index in plant.GetJointIndices(body.model_instance()):  # its floating joint
                if plant.get_joint(index).child_body().index() == body.index():
                    plant.get_joint(index).Lock(plant_context)
