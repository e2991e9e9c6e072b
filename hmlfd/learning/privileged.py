"""The privileged diagnostic's observation: the objects' true poses in place of camera features.

A policy fed these (`RecurrentConfig.observation = "privileged"`) is the learner's upper bound on
task 2: if it fails too, perception is not what limits the learned controller, control is. It is a
diagnostic, never a vision result, and only the `privileged` replay mode wires it (a test checks
that no other replay diagram gives the policy an object pose).

Per object (cup, then nut), 9 numbers, all read at the point it is located by (its grasp
file's `located_at`: the cup's base centre, the nut's middle):
- its position in the tcp's frame (m): where it is as seen from the gripper, which makes "move
  towards it" the same function of the inputs wherever it stands;
- its height above the table, and its x and y from the box (the workcell's fixed landmark): where
  it is in the task (on the table, in the box, in the cup) without saying where in the room;
- cos and sin of n * (its yaw less the tcp's): how far the gripper must turn to grasp it, with n
  the order of the object's grasp-set symmetry, 2 x its number of fingertip pairs (the cup's six
  diameters repeat every 30 degrees, n = 12; the nut's three flats every 60, n = 6), so every yaw
  that offers the same grasps gives the same numbers and no wrap of an angle makes a jump;
- the z component of its up axis (1 upright, 0 on its side), unsigned for an object that turns
  over (the nut: face down is the same nut; in closed loop a learner's drop turned it over in
  15 of 16 episodes lost at step 5, and read at its bottom face with a signed axis it looked 2 cm
  higher and upside down, a nut no demonstration had shown).
None of them is a position in the room: a policy fed these and tcp-frame actions does the same
thing for a cup 10 cm further left (the world's x and y enter only through the box).
"""

import functools
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import quaternion_matrices
from hmlfd.world.models import load_grasp_points

OBJECTS = ("cup", "nut")
POSE_SIZE = 7  # xyz + wxyz, as the station's object_poses port and the dataset hold them
NEAR_RANGE_M = 0.3  # m: an object this close to the camera is one the arm is about to grasp or set down
PER_OBJECT = 9
PRIVILEGED_FEATURES = PER_OBJECT * len(OBJECTS)


@dataclass(frozen=True)
class ObjectSymmetry:
    """What of an object's pose the features ignore: `order`, the yaw symmetry of its grasp set
    (2 x its fingertip pairs); `located_at`, the point it is read at (object frame, m); and
    `turns_over`, whether it is the same object lying on its other face."""

    order: int
    located_at: tuple
    turns_over: bool


@functools.lru_cache(maxsize=8)  # read once: training asks for every demonstration
def object_symmetries(objects: tuple = OBJECTS) -> tuple[ObjectSymmetry, ...]:
    out = []
    for name in objects:
        points = load_grasp_points(name)
        out.append(ObjectSymmetry(2 * len(points.pairs()), tuple(points.located_at), points.turns_over))
    return tuple(out)


def object_frames(object_poses: np.ndarray, symmetries: tuple[ObjectSymmetry, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(T, objects) poses (xyz + wxyz each) -> ((T, objects, 3) each object's located_at in the
    world, (T, objects, 3, 3) its rotation)."""
    poses = np.asarray(object_poses, dtype=np.float64).reshape(len(object_poses), len(symmetries), POSE_SIZE)
    R = quaternion_matrices(poses[..., 3:].reshape(-1, 4)).reshape(*poses.shape[:2], 3, 3)
    offsets = np.array([s.located_at for s in symmetries], dtype=np.float64)  # (objects, 3)
    return poses[..., :3] + np.einsum("tkij,kj->tki", R, offsets), R


def privileged_features(object_poses: np.ndarray, ee_pose: np.ndarray, symmetries: tuple[ObjectSymmetry, ...],
                        box) -> np.ndarray:
    """(T, 14) true poses (xyz + wxyz per object), (T, 7) tcp poses, the objects' symmetries and
    the box's position (3) -> (T, 18) features (see the module's docstring)."""
    poses, ee = np.asarray(object_poses, dtype=np.float64), np.asarray(ee_pose, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != POSE_SIZE * len(symmetries) or not np.all(np.isfinite(poses)):
        raise HmlfdError(f"object poses must be a finite (T, {POSE_SIZE * len(symmetries)}) array, got {poses.shape}")
    if ee.shape != (len(poses), POSE_SIZE) or not np.all(np.isfinite(ee)):
        raise HmlfdError(f"tcp poses must be a finite ({len(poses)}, {POSE_SIZE}) array, got {ee.shape}")
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (3,):
        raise HmlfdError(f"the box's position must be 3 numbers, got shape {box.shape}")
    R_WT = quaternion_matrices(ee[:, 3:])
    tcp_yaw = np.arctan2(R_WT[:, 1, 0], R_WT[:, 0, 0])
    points, rotations = object_frames(poses, symmetries)
    parts = []
    for k, symmetry in enumerate(symmetries):
        p, R, n = points[:, k], rotations[:, k], symmetry.order
        # turned over, an object's x axis still lies along a grasp of the set it offers, so
        # the yaw term needs no change
        turn = np.arctan2(R[:, 1, 0], R[:, 0, 0]) - tcp_yaw
        up = np.abs(R[:, 2, 2]) if symmetry.turns_over else R[:, 2, 2]
        in_tcp = np.einsum("tji,tj->ti", R_WT, p - ee[:, :3])  # R_WT^T (p - p_WT)
        parts.append(np.column_stack([in_tcp, p[:, 2], p[:, :2] - box[:2], np.cos(n * turn), np.sin(n * turn), up]))
    return np.concatenate(parts, axis=1)


class PrivilegedFeatureSystem(LeafSystem):
    """object_poses (14, the station's true poses), ee_pose (7) -> features (18). Diagnostic only."""

    def __init__(self, box):
        super().__init__()
        self._symmetries = object_symmetries()
        self._box = np.asarray(box, dtype=np.float64)
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * len(OBJECTS))
        self.DeclareVectorInputPort("ee_pose", POSE_SIZE)
        self.DeclareVectorOutputPort("features", PRIVILEGED_FEATURES, self._calc)

    def _calc(self, context, output):
        poses, ee = self.get_input_port(0).Eval(context), self.get_input_port(1).Eval(context)
        output.SetFromVector(privileged_features(poses[None], ee[None], self._symmetries, self._box)[0])


def box_position(scenario) -> tuple:
    """The box's origin in the world (m): the workcell's fixed landmark, welded in the scenario."""
    from hmlfd.world.models import scenario_plant

    name = scenario.task.box_model
    plant, context = scenario_plant(scenario)
    if not plant.HasBodyNamed(name):
        raise HmlfdError(f"the scenario has no body named {name!r} (task.box_model)")
    return tuple(float(v) for v in plant.EvalBodyPoseInWorld(context, plant.GetBodyByName(name)).translation())


def left_camera_in_tcp(scenario):
    """(X_TcpCamera, tan of half the field of view) of the left wrist camera (port rgb_left):
    the frame the encoder's auxiliary head locates objects in."""
    return camera_in_tcp(scenario, "rgb_left")


def rgb_camera_config(scenario, rgb_port: str):
    """The CameraConfig of the camera whose colour image the station exports as `rgb_port`."""
    cameras = [c for c in scenario.station.cameras if c.rgb_port == rgb_port]
    if not cameras:
        raise HmlfdError(f"the scenario has no camera exporting {rgb_port!r} (the policy's images come from it)")
    return cameras[0].config


def camera_in_tcp(scenario, rgb_port: str):
    """(X_TcpCamera, tan of half the field of view) of the camera whose colour image the
    station exports as `rgb_port`: its body's pose in the gripper's tcp frame."""
    from hmlfd.world.models import scenario_plant

    config = rgb_camera_config(scenario, rgb_port)
    plant, context = scenario_plant(scenario)
    model, frame = config.X_PB.base_frame.split("::")
    base = plant.GetFrameByName(frame, plant.GetModelInstanceByName(model))
    gripper = scenario.station.gripper
    tcp = plant.GetFrameByName(gripper.tcp_frame, plant.GetModelInstanceByName(gripper.model_instance))
    X_TcpBase = base.CalcPose(context, tcp)
    intrinsics = config.MakeCameras()[0].core().intrinsics()
    tan_half = 0.5 * min(intrinsics.width() / intrinsics.focal_x(), intrinsics.height() / intrinsics.focal_y())
    return X_TcpBase @ config.X_PB.GetDeterministicValue(), float(tan_half)


def stereo_geometry(scenario, ports=("rgb_left", "rgb_right")) -> tuple:
    """The stereo pair's geometry as the keypoint locator triangulates with it (EncoderConfig.stereo):
    fx, fy, cx, cy (pixels; both cameras alike) and the right camera's pose in the left camera's
    frame (4 x 4, row-major)."""
    configs = [rgb_camera_config(scenario, port).MakeCameras()[0].core().intrinsics() for port in ports]
    left = configs[0]
    values = [(i.width(), i.height(), i.focal_x(), i.focal_y(), i.center_x(), i.center_y()) for i in configs]
    if not np.allclose(values[0], values[1]):
        raise HmlfdError(f"the keypoint locator needs a stereo pair with equal intrinsics; {ports[0]} has "
                         f"{values[0]}, {ports[1]} {values[1]}")
    X_TcpLeft, X_TcpRight = (camera_in_tcp(scenario, port)[0] for port in ports)
    X_LeftRight = X_TcpLeft.inverse() @ X_TcpRight
    return (left.focal_x(), left.focal_y(), left.center_x(), left.center_y(), *X_LeftRight.GetAsMatrix4().ravel())


def object_locations(ee_pose: np.ndarray, object_poses: np.ndarray, X_TcpCamera, tan_half_fov: float,
                     max_range: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, objects, 3) each object's position (its located_at, as the privileged features read
    it) in the camera's frame (m) and (T, objects) whether it is in the camera's field of view
    (in front, within the frustum, nearer than max_range), from the recorded tcp poses (T, 7)
    and true object poses (T, 7 x objects: OBJECTS in order)."""
    ee, objects = np.asarray(ee_pose, float), np.asarray(object_poses, float)
    n = objects.shape[1] // POSE_SIZE
    R_WT = quaternion_matrices(ee[:, 3:])
    R_WC = R_WT @ X_TcpCamera.rotation().matrix()
    p_WC = ee[:, :3] + R_WT @ X_TcpCamera.translation()
    points, _ = object_frames(objects, object_symmetries(OBJECTS[:n]))
    positions = np.einsum("tji,tkj->tki", R_WC, points - p_WC[:, None])  # R_WC^T (p_WO - p_WC)
    z = positions[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (np.abs(positions[..., 0]) < tan_half_fov * z) & (np.abs(positions[..., 1]) < tan_half_fov * z)
    return positions, (z > 0.02) & (z < max_range) & inside
