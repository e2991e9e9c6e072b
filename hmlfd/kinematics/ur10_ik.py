"""UR10 inverse kinematics: closed form (ur-analytic-ik) with branch selection, and Drake's
InverseKinematics (SNOPT) as the fallback for targets the closed form cannot meet as asked.

Frames: `base` is the UR10's DH base frame (ur10::base_link), `flange` is DH frame 6
(ur10::tool0), `tcp` is the gripper's tool centre point. Targets are tcp poses in the world.
"""

from dataclasses import dataclass

import numpy as np
import ur_analytic_ik
from pydrake.math import RigidTransform, RotationMatrix

# Published UR10 (CB3) DH parameters (DESIGN.md), used here only to find link origins, so that
# a branch that puts the elbow or wrist into the table can be rejected.
DH_D = np.array([0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922])
DH_A = np.array([0.0, -0.612, -0.5723, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
VELOCITY_LIMITS = np.array([2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416])  # rad/s
JOINT_LIMITS = np.array([[-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi],
                         [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi]])
# Distance weights: moving the base costs more than moving a wrist.
JOINT_WEIGHTS = np.array([3.0, 3.0, 2.0, 1.0, 1.0, 0.5])


def dh_link_origins(q: np.ndarray) -> np.ndarray:
    """Origins of DH frames 1..6 in the base frame, shape (6, 3)."""
    T = np.eye(4)
    origins = []
    for i in range(6):
        c, s = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        A = np.array([[c, -s * ca, s * sa, DH_A[i] * c],
                      [s, c * ca, -c * sa, DH_A[i] * s],
                      [0.0, sa, ca, DH_D[i]],
                      [0.0, 0.0, 0.0, 1.0]])
        T = T @ A
        origins.append(T[:3, 3].copy())
    return np.array(origins)


@dataclass
class IkResult:
    q: np.ndarray | None
    method: str  # "analytic", "drake" or "none"
    reason: str = ""


class Ur10Kinematics:
    """FK and IK of the UR10 + gripper tcp, placed in the world as the plant has it."""

    def __init__(self, X_WBase: RigidTransform, X_FlangeTcp: RigidTransform, min_link_height: float = 0.03):
        self.X_WBase = X_WBase
        self.X_FlangeTcp = X_FlangeTcp
        self._X_BaseW = X_WBase.inverse()
        self._X_TcpFlange = X_FlangeTcp.inverse()
        self.min_link_height = min_link_height

    @classmethod
    def from_plant(cls, plant, plant_context, arm, gripper, tcp_frame="tcp"):
        base = plant.GetFrameByName("base_link", arm)
        flange = plant.GetFrameByName("tool0", arm)
        tcp = plant.GetFrameByName(tcp_frame, gripper)
        return cls(base.CalcPoseInWorld(plant_context), tcp.CalcPose(plant_context, flange))

    @classmethod
    def from_scenario(cls, scenario) -> "Ur10Kinematics":
        """The arm as the scenario places it, without building the station."""
        from hmlfd.world.models import scenario_plant

        plant, context = scenario_plant(scenario)
        arm, gripper = scenario.station.arm, scenario.station.gripper
        return cls.from_plant(plant, context, plant.GetModelInstanceByName(arm.model_instance),
                              plant.GetModelInstanceByName(gripper.model_instance), gripper.tcp_frame)

    def to_vector(self) -> tuple:
        """The two fixed frames as 32 numbers (X_WBase, X_FlangeTcp, row-major 4 x 4): what a
        policy bundle keeps to turn its tcp-frame actions into joints."""
        return tuple(float(v) for X in (self.X_WBase, self.X_FlangeTcp) for v in X.GetAsMatrix4().ravel())

    @classmethod
    def from_vector(cls, values) -> "Ur10Kinematics":
        m = np.asarray(values, dtype=np.float64).reshape(2, 4, 4)
        return cls(RigidTransform(m[0]), RigidTransform(m[1]))

    # ---- forward kinematics ----------------------------------------------------------------
    def flange_in_base(self, q) -> np.ndarray:
        return ur_analytic_ik.ur10.forward_kinematics(*map(float, q))

    def tcp_pose(self, q) -> RigidTransform:
        return self.X_WBase @ RigidTransform(self.flange_in_base(q)) @ self.X_FlangeTcp

    def tcp_matrices(self, joints) -> np.ndarray:
        """(T, 6) joint vectors -> (T, 4, 4) tcp poses in the world."""
        W, F = self.X_WBase.GetAsMatrix4(), self.X_FlangeTcp.GetAsMatrix4()
        return np.stack([W @ self.flange_in_base(q) @ F for q in np.asarray(joints, dtype=np.float64)])

    def link_heights(self, q) -> np.ndarray:
        """World z of the elbow, the wrist origins and the flange (the tcp is the target)."""
        p = dh_link_origins(np.asarray(q, float))[1:]
        return (self.X_WBase @ p.T)[2]

    # ---- inverse kinematics ----------------------------------------------------------------
    def analytic_solutions(self, X_WTcp: RigidTransform, lower=None, upper=None) -> list[np.ndarray]:
        """Every closed-form solution (up to 8 branches, each with its 2*pi wraps) inside the
        limits and with no link below `min_link_height` above the table plane z = 0."""
        lower = JOINT_LIMITS[0] if lower is None else np.maximum(lower, JOINT_LIMITS[0])
        upper = JOINT_LIMITS[1] if upper is None else np.minimum(upper, JOINT_LIMITS[1])
        X_BaseFlange = self._X_BaseW @ X_WTcp @ self._X_TcpFlange
        branches = ur_analytic_ik.ur10.inverse_kinematics(np.ascontiguousarray(X_BaseFlange.GetAsMatrix4()))
        out = []
        for q in branches:
            # 2*pi wraps move no link, so the height check runs once per branch
            if np.all(np.isfinite(q)) and np.all(self.link_heights(q) > self.min_link_height):
                out.extend(_wraps(np.asarray(q, float), lower, upper))
        return out

    def solve_relative(self, joints, relative, max_step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """(T, 6) joints and (T, 6) tcp targets relative to the tcp those joints give ([p, rotation
        vector] in the tcp's frame, kinematics/poses.py) -> (T, 6) the analytic solution nearest
        each row's joints, and (T,) which rows were solved. A row with no solution, or whose
        nearest one is more than `max_step` rad away in some joint (another branch), keeps its
        joints: the arm holds still rather than flip its elbow."""
        from hmlfd.kinematics.poses import compose_relative

        joints = np.asarray(joints, dtype=np.float64)
        targets = compose_relative(self.tcp_matrices(joints), relative)
        out, solved = joints.copy(), np.zeros(len(joints), dtype=bool)
        for i, (q, X) in enumerate(zip(joints, targets)):
            result = self.solve(RigidTransform(X), q)
            if result.q is not None and np.max(np.abs(result.q - q)) <= max_step:
                out[i], solved[i] = result.q, True
        return out, solved

    def solve(self, X_WTcp: RigidTransform, q_ref, lower=None, upper=None, drake_fallback=None) -> IkResult:
        """The analytic solution nearest to q_ref (weighted joint distance); if none is valid,
        Drake's InverseKinematics from q_ref (when a fallback solver is given)."""
        candidates = self.analytic_solutions(X_WTcp, lower, upper)
        if candidates:
            q_ref = np.asarray(q_ref, float)
            costs = [np.sum(JOINT_WEIGHTS * np.abs(q - q_ref)) for q in candidates]
            return IkResult(candidates[int(np.argmin(costs))], "analytic")
        if drake_fallback is not None:
            q = drake_fallback.solve(X_WTcp, q_ref, lower, upper)
            if q is not None and np.all(self.link_heights(q) > self.min_link_height):
                return IkResult(q, "drake")
        return IkResult(None, "none", "no IK solution within the joint limits above the table")


def _wraps(q, lower, upper):
    """All versions of q with each joint shifted by multiples of 2*pi that stay in limits."""
    options = []
    for i in range(6):
        vals = [q[i] + k * 2 * np.pi for k in (-2, -1, 0, 1, 2)]
        vals = [v for v in vals if lower[i] - 1e-9 <= v <= upper[i] + 1e-9]
        if not vals:
            return []
        options.append(vals)
    grids = np.meshgrid(*options, indexing="ij")
    return [np.array(v) for v in np.stack([g.ravel() for g in grids], axis=1)]


class DrakeIk:
    """Drake InverseKinematics + SNOPT on the station's plant: tcp position within
    `position_tolerance` and orientation within `angle_tolerance` of the target. Each solve
    evaluates kinematics in a context of its own (the IK writes positions into it), so no state
    is shared by the diagram contexts or threads that call it."""

    def __init__(self, plant, arm, gripper, tcp_frame="tcp", position_tolerance=1e-4,
                 angle_tolerance=1e-3, restarts=0, seed=0):
        from pydrake.solvers import SnoptSolver

        self._plant = plant
        self._arm = arm
        self._tcp = plant.GetFrameByName(tcp_frame, gripper)
        self._solver = SnoptSolver()
        self.position_tolerance = position_tolerance
        self.angle_tolerance = angle_tolerance
        self.restarts = restarts
        self._seed = seed
        self._arm_q_index = plant.GetPositionsFromArray(arm, np.arange(plant.num_positions(), dtype=float)).astype(int)

    def solve(self, X_WTcp: RigidTransform, q_ref, lower=None, upper=None):
        from pydrake.multibody.inverse_kinematics import InverseKinematics

        lower = JOINT_LIMITS[0] if lower is None else np.asarray(lower, float)
        upper = JOINT_LIMITS[1] if upper is None else np.asarray(upper, float)
        context = self._plant.CreateDefaultContext()
        q_full = self._plant.GetPositions(context).copy()
        rng = np.random.default_rng(self._seed)  # per call: the same target, the same answer
        for attempt in range(self.restarts + 1):
            ik = InverseKinematics(self._plant, context, with_joint_limits=False)
            q_var = ik.q()
            world = self._plant.world_frame()
            tol = np.full(3, self.position_tolerance)
            p = X_WTcp.translation()
            ik.AddPositionConstraint(self._tcp, np.zeros(3), world, p - tol, p + tol)
            ik.AddOrientationConstraint(self._tcp, RotationMatrix(), world, X_WTcp.rotation(), self.angle_tolerance)
            prog = ik.get_mutable_prog()
            lo, hi = q_full.copy(), q_full.copy()
            lo[self._arm_q_index], hi[self._arm_q_index] = lower, upper
            prog.AddBoundingBoxConstraint(lo, hi, q_var)
            guess = q_full.copy()
            guess[self._arm_q_index] = q_ref if attempt == 0 else rng.uniform(lower, upper)
            result = self._solver.Solve(prog, guess)
            if result.is_success():
                return result.GetSolution(q_var)[self._arm_q_index]
        return None
