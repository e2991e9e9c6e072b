"""Random piles of one kind of object in the bin (Algorithm 2 of the thesis).

N objects are dropped from random cells of a 3D grid above the bin with random orientations,
simulated until every object is still (a velocity criterion, not a fixed time), and objects that
ended outside the bin are removed (parked far away, out of every camera and every label). The
overhead depth and label cameras then image the pile.

Contact: compliant hydroelastic (the object models carry the properties) at 5 ms steps settles a
pile; point contact never does (DESIGN.md; measured here: 15 nuts still jitter, max |v| 0.46, after 4 s).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    CollisionFilterDeclaration,
    GeometrySet,
    Role,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import ModelDirective, ModelDirectives, ProcessModelDirectives
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from hmlfd.errors import HmlfdError
from hmlfd.grasping.labels import FingerConfig
from hmlfd.world.models import GraspPoints, load_grasp_points, make_parser
from hmlfd.world.scenario import StationCamera, load_typed_yaml
from hmlfd.world.station import add_camera, add_render_scene

PARKING_Z = -10.0  # m: where objects that fell outside the bin are put, far from every camera


@dataclass
class PileConfig:
    counts: dict[str, int] = field(default_factory=lambda: {"cup": 8, "nut": 15})
    grid_low: list[float] = field(default_factory=lambda: [-0.15, -0.10, 0.25])  # bin frame, m
    grid_high: list[float] = field(default_factory=lambda: [0.15, 0.10, 0.45])
    grid_shape: list[int] = field(default_factory=lambda: [4, 3, 3])
    settle_speed: float = 0.03  # m/s and rad/s: every generalized velocity below this ...
    settle_hold: float = 0.2  # ... for this long counts as settled
    check_period: float = 0.05  # s between checks
    max_time: float = 6.0  # s of simulated time before the pile is taken as it is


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
    return load_typed_yaml(path, PileScenario, "pile scenario")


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


def build_pile_diagram(scenario: PileScenario, object_name: str) -> PileDiagram:
    """Plant (bin + counts[object_name] instances of the object) with the overhead cameras."""
    if object_name not in scenario.pile.counts:
        known = ", ".join(sorted(scenario.pile.counts))
        raise HmlfdError(f"unknown object {object_name!r} (the pile scenario knows: {known})")
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    parser = make_parser(plant)
    ProcessModelDirectives(ModelDirectives(directives=scenario.directives), parser)
    parser.SetAutoRenaming(True)
    objects, probes = [], []
    points = load_grasp_points(object_name)
    cube = Box(points.cube_size, points.cube_size, points.cube_size)
    for k in range(scenario.pile.counts[object_name]):
        (instance,) = parser.AddModels(url=f"package://hmlfd/objects/{object_name}.sdf")
        body = plant.GetBodyByName(object_name, instance)
        objects.append(body)
        # The fingertip cubes ride on the object as collision geometry that physics never sees
        # (filtered against everything below); labelling lifts that filter for one query.
        probes.append([[plant.RegisterCollisionGeometry(body, RigidTransform(tip), cube, f"probe_{g}_{side}",
                                                        CoulombFriction(0.0, 0.0))
                        for side, tip in (("a", grasp.fingertip_a), ("b", grasp.fingertip_b))]
                       for g, grasp in enumerate(points.grasps)])
    plant.Finalize()
    probe_set = GeometrySet([i for per_object in probes for pair in per_object for i in pair])
    everything = GeometrySet(scene_graph.model_inspector().GetAllGeometryIds(Role.kProximity))
    scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(probe_set, everything))
    render_scene = add_render_scene(builder, plant, scene_graph)
    for camera in scenario.cameras:
        add_camera(builder, plant, render_scene, camera)
    diagram = builder.Build()
    bin_body = plant.GetBodyByName(scenario.bin_model)
    bin_pose = plant.EvalBodyPoseInWorld(plant.CreateDefaultContext(), bin_body)
    return PileDiagram(scenario, object_name, diagram, plant, objects, bin_pose, scene_graph, np.array(probes, dtype=object),
                       points)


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


def generate_pile(pd: PileDiagram, seed: int) -> Pile:
    cfg = pd.scenario.pile
    rng = np.random.default_rng([seed, 2])
    context = pd.diagram.CreateDefaultContext()
    plant_context = pd.plant.GetMyMutableContextFromRoot(context)
    for body, X in zip(pd.objects, drop_poses(cfg, len(pd.objects), rng, pd.bin_pose)):
        pd.plant.SetFreeBodyPose(plant_context, body, X)
    simulator = Simulator(pd.diagram, context)
    still_since, settled = None, False
    while context.get_time() < cfg.max_time:
        simulator.AdvanceTo(context.get_time() + cfg.check_period)
        if np.abs(pd.plant.GetVelocities(plant_context)).max() < cfg.settle_speed:
            still_since = context.get_time() if still_since is None else still_since
            if context.get_time() - still_since >= cfg.settle_hold - 1e-9:
                settled = True
                break
        else:
            still_since = None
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


def _inside_bin(pd: PileDiagram, X_WO: RigidTransform) -> bool:
    p = pd.bin_pose.inverse() @ X_WO.translation()
    hx, hy = pd.scenario.bin_inner_half_size
    return bool(abs(p[0]) < hx and abs(p[1]) < hy and -0.01 < p[2] < pd.scenario.bin_height)


def _pose7(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.translation(), X.rotation().ToQuaternion().wxyz()])
