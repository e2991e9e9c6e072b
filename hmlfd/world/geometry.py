"""Camera and object geometry that recording, learning and replay share: where the box and the
wrist cameras are, what of an object's pose matters (its grasp-set symmetry and the point it is
read at), where the objects are as a camera sees them, and the top-down grasp of a fingertip pair."""

import functools
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import quaternion_matrices
from hmlfd.world.models import load_grasp_points

OBJECTS = ("cup", "nut")
POSE_SIZE = 7  # xyz + wxyz, as the station's object_poses port and the dataset hold them
NEAR_RANGE_M = 0.3  # m: an object this close to the camera is one the arm is about to grasp or set down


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


def box_position(scenario) -> tuple:
    """The box's origin in the world (m): the task's first landmark (task 2: its box) where the
    task file puts it, as the learner's box_in_tcp input reads it. A landmark drawn per episode
    has no one position: its recorded landmark_poses say where it was."""
    from hmlfd.world.models import scenario_plant, task_body

    task = scenario.task
    if not task.landmarks:
        raise HmlfdError(f"task {task.name!r} has no landmark for the learner's box input")
    if task.landmarks[0].moves:
        raise HmlfdError(f"task {task.name!r}: the {task.landmarks[0].name} moves between episodes, so the "
                         "learner's fixed box input (state input box_in_tcp, anchor box) cannot hold it")
    plant, context = scenario_plant(scenario)
    X = plant.EvalBodyPoseInWorld(context, task_body(plant, task.landmarks[0].name))
    return tuple(float(v) for v in X.translation())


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
                     models: tuple = OBJECTS, max_range: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, objects, 3) each object's position (its located_at, as the privileged features read
    it) in the camera's frame (m) and (T, objects) whether it is in the camera's field of view
    (in front, within the frustum, nearer than max_range), from the recorded tcp poses (T, 7)
    and true object poses (T, 7 x objects) of the first objects of a recording, whose `models` (in
    the recording's order; task 2: cup, nut) give their symmetries."""
    ee, objects = np.asarray(ee_pose, float), np.asarray(object_poses, float)
    n = objects.shape[1] // POSE_SIZE
    R_WT = quaternion_matrices(ee[:, 3:])
    R_WC = R_WT @ X_TcpCamera.rotation().matrix()
    p_WC = ee[:, :3] + R_WT @ X_TcpCamera.translation()
    if n > len(models):
        raise HmlfdError(f"object poses of {n} objects, but the models of {len(models)} ({', '.join(models)})")
    points, _ = object_frames(objects, object_symmetries(tuple(models[:n])))
    positions = np.einsum("tji,tkj->tki", R_WC, points - p_WC[:, None])  # R_WC^T (p_WO - p_WC)
    z = positions[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (np.abs(positions[..., 0]) < tan_half_fov * z) & (np.abs(positions[..., 1]) < tan_half_fov * z)
    return positions, (z > 0.02) & (z < max_range) & inside


def top_down_grasp(X_WO: RigidTransform, fingertip_a, fingertip_b) -> RigidTransform:
    """The tcp pose that puts the fingertips on a grasp point pair, approaching straight down:
    tcp at their midpoint, gripper x along a->b (flattened to horizontal), z pointing down."""
    pa, pb = X_WO @ np.asarray(fingertip_a), X_WO @ np.asarray(fingertip_b)
    pa, pb = np.ravel(pa), np.ravel(pb)
    x = pb - pa
    x[2] = 0.0
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    R = RotationMatrix(np.column_stack([x, y, z]))
    return RigidTransform(R, (pa + pb) / 2)
