"""An episode's randomness, drawn from its seed: where the objects start, the teacher's targets
and choices (Algorithm 1's injected randomness). The teacher records from it, and replay and
evaluation draw their held-out episodes from it."""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from hmlfd.world.scenario import Scenario


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything random about one demonstration. The same spec gives the same episode."""

    seed: int
    cup_pose: tuple  # (x, y, yaw) on the table
    nut_pose: tuple
    place_xy: tuple  # where the cup with the nut goes at the end
    box_offset: tuple  # (dx, dy) of the cup's target from the box centre
    joint_limit_set: int
    speed_fraction: float
    approach_height: float
    lift_height: float
    demo_seed: int  # grasp choices; differs from `seed` only when a test asks
    cup_shift: tuple = (0.0, 0.0)  # (dx, dy) m the cup and nut are moved once the nut is in (DemonstratorConfig)


def sample_episode(scenario: Scenario, seed: int) -> EpisodeSpec:
    """Draws an episode from `seed` (numpy Generator). Object placement and the teacher's own
    randomness use separate streams, so a test can vary one and keep the other."""
    task, demo = scenario.task, scenario.demonstrator
    world = np.random.default_rng([seed, 0])

    def in_region(region):
        return tuple(float(v) for v in world.uniform(region.low, region.high))

    cup = in_region(task.cup_region) + (float(world.uniform(-np.pi, np.pi)),)
    nut = in_region(task.nut_region) + (float(world.uniform(-np.pi, np.pi)),)
    place = in_region(task.place_region)
    teacher = np.random.default_rng([seed, 1])
    j = demo.box_target_jitter
    return EpisodeSpec(
        seed=int(seed),
        cup_pose=cup,
        nut_pose=nut,
        place_xy=place,
        box_offset=tuple(float(v) for v in teacher.uniform(-j, j, 2)),
        joint_limit_set=int(teacher.integers(len(demo.joint_limit_sets))),
        speed_fraction=float(teacher.uniform(*demo.speed_fraction)),
        approach_height=float(teacher.uniform(*demo.approach_height)),
        lift_height=float(teacher.uniform(*demo.lift_height)),
        demo_seed=int(seed),
        cup_shift=_shift(teacher, demo.cup_shift),
    )


def _shift(rng, size: float) -> tuple:
    """(dx, dy) of length size/2 to size in a random direction (drawn last, so that a scenario
    without a shift draws everything else as before)."""
    length, angle = rng.uniform(0.5, 1.0) * size, rng.uniform(-np.pi, np.pi)
    return (float(length * np.cos(angle)), float(length * np.sin(angle))) if size > 0 else (0.0, 0.0)


def initial_object_poses(spec: EpisodeSpec) -> dict:
    """Where the episode's objects start: on the table at their (x, y, yaw)."""
    def on_table(x, y, yaw):
        return RigidTransform(RotationMatrix.MakeZRotation(yaw), [x, y, 0.0])

    return {"cup": on_table(*spec.cup_pose), "nut": on_table(*spec.nut_pose)}
