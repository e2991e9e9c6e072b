"""Random piles of one kind of object in the bin (Algorithm 2 of the thesis).

N objects are dropped from random cells of a 3D grid above the bin with random orientations,
simulated until every object is still (a velocity criterion, not a fixed time), and objects that
ended outside the bin are removed (parked far away, out of every camera and every label). The
overhead depth and label cameras then image the pile.

Contact: compliant hydroelastic (the object models carry the properties) at 5 ms steps settles a
pile; point contact never does (measured here: 15 nuts still jitter, max |v| 0.46, after 4 s).
Hydroelastic costs about 8 times point contact per simulated second, so the fall (the first
`fall_time` s: free flight and the first impacts) runs in point contact on a copy of the plant,
and the scenario's contact model takes the state from there and settles the pile. Still means
every point of every object slower than `settle_speed` (`settle_measure: point_speed`): a nut
turning at 0.03 rad/s, which the older per-coordinate measure (`generalized`) waited on, moves
its rim by half a millimetre a second.
"""

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    CollisionFilterDeclaration,
    Cylinder,
    GeometrySet,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import ModelDirective, ModelDirectives, ProcessModelDirectives
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from hmlfd.errors import HmlfdError
from hmlfd.grasping.labels import FingerConfig
from hmlfd.kinematics.poses import quaternion_matrices
from hmlfd.world.models import GraspPoints, load_grasp_points, make_parser
from hmlfd.world.scenario import StationCamera, load_typed_yaml
from hmlfd.world.station import add_camera, add_render_scene

PARKING_Z = -10.0  # m: where objects that fell outside the bin are put, far from every camera
SETTLE_MEASURES = ("point_speed", "generalized")
FALLEN_DEPTH = 0.05  # m below the bin's base: an object this low has fallen out of the bin
STACKED_GAP = 0.005  # m: an object whose lowest point is this far above the floor rests on others
TILTED_DEG = 20.0  # degrees from lying as modelled: leaning


@dataclass
class PileConfig:
    counts: dict[str, int] = field(default_factory=lambda: {"cup": 15, "nut": 40})
    grid_low: list[float] = field(default_factory=lambda: [-0.15, -0.10, 0.25])  # bin frame, m
    grid_high: list[float] = field(default_factory=lambda: [0.15, 0.10, 0.65])
    grid_shape: list[int] = field(default_factory=lambda: [4, 3, 5])
    settle_speed: float = 0.005  # m/s: every object slower than this (see settle_measure) ...
    settle_hold: float = 0.2  # ... for this long counts as settled
    check_period: float = 0.05  # s between checks
    max_time: float = 6.0  # s of simulated time before the pile is taken as it is
    # how fast an object is: "point_speed", the fastest of its points (|v| + |w| x its radius);
    # "generalized", the largest of its velocity coordinates (m/s and rad/s alike)
    settle_measure: str = "point_speed"
    fall_time: float = 1.0  # s of the fall in point contact first (0: all in the scenario's model)

    def check(self, where: str = "pile") -> None:
        """A one-line HmlfdError for settings that cannot make a pile."""
        if self.settle_measure not in SETTLE_MEASURES:
            raise HmlfdError(f"{where}.settle_measure must be one of {', '.join(SETTLE_MEASURES)}, got {self.settle_measure!r}")
        if not 0.0 <= self.fall_time <= self.max_time:
            raise HmlfdError(f"{where}.fall_time must be in [0, max_time = {self.max_time}], got {self.fall_time}")


@dataclass
class PileScenario:
    plant_config: MultibodyPlantConfig = field(default_factory=MultibodyPlantConfig)
    directives: list[ModelDirective] = field(default_factory=list)
    cameras: list[StationCamera] = field(default_factory=list)
    bin_model: str = "bin"
    bin_inner_half_size: list[float] = field(default_factory=lambda: [0.20, 0.15])
    bin_height: float = 0.15
    bin_floor_height: float = 0.01  # m, top of the bin's floor above its frame
    pile: PileConfig = field(default_factory=PileConfig)
    fingers: FingerConfig = field(default_factory=FingerConfig)  # the gripper the labels are for


def load_pile_scenario(path: str | Path) -> PileScenario:
    scenario = load_typed_yaml(path, PileScenario, "pile scenario")
    scenario.pile.check(f"pile scenario {path}: pile")
    return scenario


@dataclass
class PileDiagram:
    scenario: PileScenario
    object_name: str
    diagram: object
    plant: object
    objects: list  # body of each object instance
    bin_pose: RigidTransform
    scene_graph: object
    probes: np.ndarray  # (objects, grasps, 2) GeometryId of each fingertip cube
    grasp_points: GraspPoints
    corners: np.ndarray  # (8 x geometries, 3) the object's collision geometry's bounding-box corners, its frame
    fall: object = None  # (diagram, plant, objects) in point contact, for the fall; None: no fall stage

    @property
    def radius(self) -> float:
        """m: the farthest an object's collision geometry reaches from its body origin."""
        return float(np.linalg.norm(self.corners, axis=1).max(initial=0.0))


def _add_objects(builder, scenario: PileScenario, object_name: str, plant_config: MultibodyPlantConfig, probes: bool):
    """A plant of the bin and counts[object_name] objects: (plant, scene_graph, bodies, probe ids,
    the object's grasp points)."""
    plant, scene_graph = AddMultibodyPlant(plant_config, builder)
    parser = make_parser(plant)
    ProcessModelDirectives(ModelDirectives(directives=scenario.directives), parser)
    parser.SetAutoRenaming(True)
    objects, probe_ids = [], []
    points = load_grasp_points(object_name)
    cube = Box(points.cube_size, points.cube_size, points.cube_size)
    for k in range(scenario.pile.counts[object_name]):
        (instance,) = parser.AddModels(url=f"package://hmlfd/objects/{object_name}.sdf")
        body = plant.GetBodyByName(object_name, instance)
        objects.append(body)
        if probes:
            # The fingertip cubes ride on the object as collision geometry that physics never sees
            # (filtered against everything below); labelling lifts that filter for one query.
            probe_ids.append([[plant.RegisterCollisionGeometry(body, RigidTransform(tip), cube, f"probe_{g}_{side}",
                                                               CoulombFriction(0.0, 0.0))
                               for side, tip in (("a", grasp.fingertip_a), ("b", grasp.fingertip_b))]
                              for g, grasp in enumerate(points.grasps)])
    plant.Finalize()
    return plant, scene_graph, objects, probe_ids, points


def _shape_corners(shape) -> np.ndarray:
    """(8, 3) the corners of a shape's bounding box in its own frame."""
    if isinstance(shape, Box):
        half = 0.5 * np.array([shape.width(), shape.depth(), shape.height()])
    elif isinstance(shape, Cylinder):
        half = np.array([shape.radius(), shape.radius(), 0.5 * shape.length()])
    elif isinstance(shape, Sphere):
        half = np.full(3, shape.radius())
    else:
        raise HmlfdError(f"pile objects are made of boxes, cylinders and spheres, not a {type(shape).__name__}")
    return np.array(np.meshgrid(*[[-h, h] for h in half], indexing="ij")).reshape(3, -1).T


def _geometry_points(plant, scene_graph, body, excluded) -> np.ndarray:
    """(8 x geometries, 3) the bounding-box corners of `body`'s collision geometry (less the
    `excluded` ids), in the body's frame."""
    inspector = scene_graph.model_inspector()
    corners = [inspector.GetPoseInFrame(g).multiply(_shape_corners(inspector.GetShape(g)).T).T
               for g in plant.GetCollisionGeometriesForBody(body) if g not in excluded]
    return np.concatenate(corners) if corners else np.zeros((0, 3))


def model_top(pd: "PileDiagram") -> float:
    """m: the top of the object as modelled (standing in its own frame), from its collision geometry."""
    return float(pd.corners[:, 2].max())


def build_pile_diagram(scenario: PileScenario, object_name: str) -> PileDiagram:
    """Plant (bin + counts[object_name] instances of the object) with the overhead cameras."""
    scenario.pile.check()
    if object_name not in scenario.pile.counts:
        known = ", ".join(sorted(scenario.pile.counts))
        raise HmlfdError(f"unknown object {object_name!r} (the pile scenario knows: {known})")
    builder = DiagramBuilder()
    plant, scene_graph, objects, probes, points = _add_objects(builder, scenario, object_name, scenario.plant_config,
                                                               probes=True)
    probe_set = GeometrySet([i for per_object in probes for pair in per_object for i in pair])
    everything = GeometrySet(scene_graph.model_inspector().GetAllGeometryIds(Role.kProximity))
    scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(probe_set, everything))
    render_scene = add_render_scene(builder, plant, scene_graph)
    for camera in scenario.cameras:
        add_camera(builder, plant, render_scene, camera)
    diagram = builder.Build()
    bin_body = plant.GetBodyByName(scenario.bin_model)
    bin_pose = plant.EvalBodyPoseInWorld(plant.CreateDefaultContext(), bin_body)
    corners = _geometry_points(plant, scene_graph, objects[0], set(np.ravel(probes[0]))) if objects else np.zeros((0, 3))
    fall = None
    if scenario.pile.fall_time > 0:  # the same plant in point contact, no cameras, no probes
        fall_builder = DiagramBuilder()
        point = copy.copy(scenario.plant_config)
        point.contact_model = "point"
        fall_plant, _, fall_objects, _, _ = _add_objects(fall_builder, scenario, object_name, point, probes=False)
        fall = (fall_builder.Build(), fall_plant, fall_objects)
    return PileDiagram(scenario, object_name, diagram, plant, objects, bin_pose, scene_graph, np.array(probes, dtype=object),
                       points, corners, fall)


@dataclass
class Pile:
    seed: int
    object_name: str
    poses: np.ndarray  # (N, 7) xyz + wxyz of every object, world frame (parked ones too)
    in_bin: np.ndarray  # (N,) bool
    settle_time: float  # s simulated until settled (max_time if it never did)
    settled: bool
    images: dict  # port name -> image array (depth HxWx1 float32 m, label HxWx1 int16)
    body_labels: np.ndarray  # (N,) the render label of each object's body
    free: np.ndarray  # (N, grasps) bool: collision-free user-defined grasp points
    cameras: dict  # camera name -> {"X_WC": 4x4 pose in world, "K": 3x3 intrinsics}


def drop_poses(config: PileConfig, count: int, rng: np.random.Generator, X_WBin: RigidTransform) -> list:
    """Random distinct grid cells above the bin and random orientations (Algorithm 2)."""
    axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(config.grid_low, config.grid_high, config.grid_shape)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if count > len(cells):
        raise HmlfdError(f"{count} objects but only {len(cells)} grid cells to drop them from")
    chosen = cells[rng.choice(len(cells), count, replace=False)]
    return [X_WBin @ RigidTransform(RollPitchYaw(rng.uniform(-np.pi, np.pi, 3)), p) for p in chosen]


def object_speed(pd: PileDiagram, plant_context) -> float:
    """The fastest object of the pile under the scenario's settle_measure: "point_speed", m/s,
    of the objects not fallen out of the bin (they fall for ever, and are removed anyway);
    "generalized", m/s and rad/s, every object's (as before 2026-12-18)."""
    if pd.scenario.pile.settle_measure == "generalized":
        return float(np.abs(pd.plant.GetVelocities(plant_context)).max(initial=0.0))
    radius = pd.radius
    speeds = [np.linalg.norm(V.translational()) + radius * np.linalg.norm(V.rotational())
              for V in (pd.plant.EvalBodySpatialVelocityInWorld(plant_context, b) for b in pd.objects
                        if not _fallen_out(pd, pd.plant.EvalBodyPoseInWorld(plant_context, b)))]
    return float(max(speeds, default=0.0))


def _fall(pd: PileDiagram, drops: list, context) -> None:
    """The first fall_time s in point contact, from `drops`; leaves the state in `context`."""
    diagram, plant, objects = pd.fall
    fall_context = diagram.CreateDefaultContext()
    fall_plant_context = plant.GetMyMutableContextFromRoot(fall_context)
    for body, X in zip(objects, drops):
        plant.SetFreeBodyPose(fall_plant_context, body, X)
    Simulator(diagram, fall_context).AdvanceTo(pd.scenario.pile.fall_time)
    context.SetTime(fall_context.get_time())
    pd.plant.SetPositionsAndVelocities(pd.plant.GetMyMutableContextFromRoot(context),
                                       plant.GetPositionsAndVelocities(fall_plant_context))


def settle_pile(pd: PileDiagram, seed: int) -> tuple[object, bool]:
    """Drops pile `seed` and simulates it until still (or max_time): (the diagram context as it
    lies, settled)."""
    cfg = pd.scenario.pile
    rng = np.random.default_rng([seed, 2])
    context = pd.diagram.CreateDefaultContext()
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    drops = drop_poses(cfg, len(pd.objects), rng, pd.bin_pose)
    if pd.fall is not None:
        _fall(pd, drops, context)
    else:
        for body, X in zip(pd.objects, drops):
            pd.plant.SetFreeBodyPose(plant_context, body, X)
    simulator = Simulator(pd.diagram, context)
    still_since = None
    while context.get_time() < cfg.max_time:
        simulator.AdvanceTo(context.get_time() + cfg.check_period)
        if object_speed(pd, plant_context) < cfg.settle_speed:
            still_since = context.get_time() if still_since is None else still_since
            if context.get_time() - still_since >= cfg.settle_hold - 1e-9:
                return context, True
        else:
            still_since = None
    return context, False


def settled_drift(pd: PileDiagram, context, seconds: float = 1.0) -> float:
    """m: how far the farthest-moving point of any object in the bin goes in `seconds` more of
    simulation from the pile in `context`, its velocities zeroed first (as a pile is handed on):
    how still a pile called settled is. Moves `context` on."""
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    before = [pd.plant.EvalBodyPoseInWorld(plant_context, b) for b in pd.objects]
    kept = [_inside_bin(pd, X) for X in before]  # the pile: not the objects that fell out
    pd.plant.SetVelocities(plant_context, np.zeros(pd.plant.num_velocities()))
    Simulator(pd.diagram, context).AdvanceTo(context.get_time() + seconds)
    after = [pd.plant.EvalBodyPoseInWorld(plant_context, b) for b in pd.objects]
    return float(max((np.linalg.norm(a.translation() - b.translation())
                      + pd.radius * abs((a.rotation().inverse() @ b.rotation()).ToAngleAxis().angle())
                      for a, b, inside in zip(before, after, kept) if inside), default=0.0))


def generate_pile(pd: PileDiagram, seed: int) -> Pile:
    context, settled = settle_pile(pd, seed)
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    settle_time = context.get_time()

    in_bin = np.array([_inside_bin(pd, pd.plant.EvalBodyPoseInWorld(plant_context, b)) for b in pd.objects])
    for k, body in enumerate(pd.objects):
        if not in_bin[k]:  # removed: out of sight and out of every label
            pd.plant.SetFreeBodyPose(plant_context, body, RigidTransform([3.0 * k, 0.0, PARKING_Z]))
    pd.plant.SetVelocities(plant_context, np.zeros(pd.plant.num_velocities()))
    poses = np.array([_pose7(pd.plant.EvalBodyPoseInWorld(plant_context, b)) for b in pd.objects])
    images, cameras = image_pile(pd, context)
    labels = np.array([int(b.index()) for b in pd.objects])
    free = free_grasps(pd, context) & in_bin[:, None]
    return Pile(int(seed), pd.object_name, poses, in_bin, settle_time, settled, images, labels, free, cameras)


def image_pile(pd: PileDiagram, context) -> tuple[dict, dict]:
    """(images, cameras): every camera port's image (port name -> array) and each camera's
    {"X_WC": 4x4, "K": 3x3}, for the pile as it lies in `context`."""
    images, cameras = {}, {}
    for camera in pd.scenario.cameras:
        for port in (camera.depth_port, camera.label_port, camera.rgb_port):
            if port:
                images[port] = np.array(pd.diagram.GetOutputPort(port).Eval(context).data)
        if camera.depth_port:  # out of range -> the far plane, so every pixel is a finite depth
            depth = images[camera.depth_port]
            depth[~np.isfinite(depth)] = camera.config.z_far
        X_WB = pd.diagram.GetOutputPort(f"{camera.config.name}_pose").Eval(context)
        X_WC = X_WB @ camera.config.X_BD.GetDeterministicValue()
        K = camera.config.MakeCameras()[1].core().intrinsics().intrinsic_matrix()
        cameras[camera.config.name] = {"X_WC": X_WC.GetAsMatrix4(), "K": np.array(K)}
    return images, cameras


def project(points_W: np.ndarray, X_WC: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of world points (..., 3) in a Drake camera (x right, y down, z forward)."""
    X_CW = np.linalg.inv(X_WC)
    p = points_W @ X_CW[:3, :3].T + X_CW[:3, 3]
    uvw = p @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def free_grasps(pd: PileDiagram, context) -> np.ndarray:
    """(objects, grasps) bool: a grasp is free when neither of its fingertip cubes penetrates
    any other geometry (other objects, the bin). Only probe-vs-world pairs are computed."""
    sg_context = pd.scene_graph.GetMyMutableContextFromRoot(context)
    manager = pd.scene_graph.collision_filter_manager(sg_context)
    probe_ids = list(pd.probes.ravel())
    inspector = pd.scene_graph.model_inspector()
    others = [g for g in inspector.GetAllGeometryIds(Role.kProximity) if g not in set(probe_ids)]
    lift = (CollisionFilterDeclaration()
            .AllowBetween(GeometrySet(probe_ids), GeometrySet(others))
            .ExcludeWithin(GeometrySet(others))
            .ExcludeWithin(GeometrySet(probe_ids)))
    filter_id = manager.ApplyTransient(lift)
    try:
        query = pd.scene_graph.get_query_output_port().Eval(sg_context)
        hits = {g for pair in query.ComputePointPairPenetration() for g in (pair.id_A, pair.id_B)}
    finally:
        manager.RemoveDeclaration(filter_id)
    blocked = np.vectorize(lambda g: g in hits, otypes=[bool])(pd.probes)
    return ~blocked.any(axis=2)


def pile_shape(pd: PileDiagram, poses7: np.ndarray) -> tuple[float, float]:
    """How much of a pile is a pile: the fraction of its objects whose lowest point lies more than
    STACKED_GAP above the bin floor (resting on others), and the fraction tilted more than
    TILTED_DEG from lying as modelled (leaning)."""
    R = quaternion_matrices(poses7[:, 3:])
    lowest = np.einsum("nij,kj->nki", R, pd.corners)[..., 2].min(axis=1) + poses7[:, 2]
    floor = pd.bin_pose.translation()[2] + pd.scenario.bin_floor_height
    tilt = np.degrees(np.arccos(np.clip(np.abs(R[:, 2, 2]), 0.0, 1.0)))
    return float(np.mean(lowest - floor > STACKED_GAP)), float(np.mean(tilt > TILTED_DEG))


def _fallen_out(pd: PileDiagram, X_WO: RigidTransform) -> bool:
    """Below the bin's base: fallen past its walls, never to come back (the pile world has no table)."""
    return bool((pd.bin_pose.inverse() @ X_WO.translation())[2] < -FALLEN_DEPTH)


def _inside_bin(pd: PileDiagram, X_WO: RigidTransform) -> bool:
    p = pd.bin_pose.inverse() @ X_WO.translation()
    hx, hy = pd.scenario.bin_inner_half_size
    return bool(abs(p[0]) < hx and abs(p[1]) < hy and -0.01 < p[2] < pd.scenario.bin_height)


def _pose7(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.translation(), X.rotation().ToQuaternion().wxyz()])
