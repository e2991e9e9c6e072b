"""Our model files (models/) as the Drake package `hmlfd`, and the objects' grasp points."""

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser

from hmlfd import MODELS_DIR
from hmlfd.errors import HmlfdError
from hmlfd.world.scenario import load_typed_yaml

PACKAGE_NAME = "hmlfd"


def make_parser(plant) -> Parser:
    """A Parser that resolves package://hmlfd/... to models/ (nothing is fetched online)."""
    parser = Parser(plant)
    parser.package_map().Add(PACKAGE_NAME, str(MODELS_DIR))
    return parser


@dataclass
class GraspPoint:
    """One user-defined grasp: where the two fingertip pads go, in the object's frame."""

    name: str = ""
    fingertip_a: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    fingertip_b: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class GraspPoints:
    """The contents of models/objects/<object>.grasps.yaml."""

    cube_size: float = 0.01
    grasps: list[GraspPoint] = field(default_factory=list)
    # the point (object frame, m) the learner's features and locating labels give for the
    # object, and whether it is the same object lying on its other face (then that point is
    # its middle, so turning it over does not move it)
    located_at: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    turns_over: bool = False

    def pairs(self) -> np.ndarray:
        """All grasps as an array (num_grasps, 2, 3): fingertip a and b, object frame."""
        return np.array([[g.fingertip_a, g.fingertip_b] for g in self.grasps], dtype=float)


def scenario_plant(scenario):
    """The scenario's models alone in a finalized MultibodyPlant, and its default context: for
    fixed frames (cameras, the arm's base, the tcp) without building the station."""
    from pydrake.multibody.parsing import ModelDirectives, ProcessModelDirectives
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    ProcessModelDirectives(ModelDirectives(directives=station_directives(scenario)), make_parser(plant))
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


def station_directives(scenario) -> list:
    """The station's model directives, then those of its task's landmarks and objects."""
    from hmlfd.world.task import task_directives

    return [*scenario.station.directives, *task_directives(scenario.task)]


def task_body(plant, name: str):
    """The body of the task's object or landmark `name`: the one body of its model instance (so
    that two instances of one model are told apart)."""
    if not plant.HasModelInstanceNamed(name):
        raise HmlfdError(f"the plant has no object or landmark named {name!r}")
    return plant.get_body(plant.GetBodyIndices(plant.GetModelInstanceByName(name))[0])


def task_body_indices(plant, task) -> dict:
    """name -> body index (int) of every object and landmark of `task`."""
    return {name: int(task_body(plant, name).index()) for name in (*task.object_names, *task.landmark_names)}


def grasp_points_path(object_name: str) -> Path:
    return MODELS_DIR / "objects" / f"{object_name}.grasps.yaml"


def load_grasp_points(object_name: str) -> GraspPoints:
    path = grasp_points_path(object_name)
    if not path.is_file():
        raise HmlfdError(f"object {object_name!r} has no grasp points file {path}")
    points = load_typed_yaml(path, GraspPoints, "grasp points")
    if not points.grasps:
        raise HmlfdError(f"grasp points {path}: no grasps listed")
    if len(points.located_at) != 3 or not np.all(np.isfinite(points.located_at)):
        raise HmlfdError(f"grasp points {path}: located_at must be 3 finite numbers, got {points.located_at}")
    return points


@functools.lru_cache(maxsize=8)
def located_at(object_name: str) -> np.ndarray:
    """The point an object is read at (its grasp file's located_at, object frame): the nut's middle."""
    point = np.array(load_grasp_points(object_name).located_at, dtype=float)
    point.setflags(write=False)  # shared by every caller
    return point
