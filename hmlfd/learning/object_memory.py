"""Where the located objects are while the wrist cameras do not see them: a world-frame memory.

In task 2 the wrist cameras see the nut in the first second (from 0.6 m) and then not again for
about 8 s, until the arm is well on its way to it (50 knocked-cup demonstrations); the cup leaves
the view once it is in the box. A policy that aims at what the locating head sees now has no nut
to aim at when it must set off towards it, and the head, asked about an object out of view,
answers with anything (in closed loop it gave in-view logits of 25-38 for a nut 80 cm out of the
picture).

`ObjectMemory` carries each located object's world position from tick to tick, a Kalman filter
per object with an isotropic variance:
- it starts from a prior, the mean and spread of where the training demonstrations' objects
  stood at their first frame (the scenario's regions, as the data shows them);
- at each 10 Hz tick the variance grows by the process std squared (PROCESS_STD_M unless the
  bundle says otherwise), and for an object within
  CARRY_RADIUS_M of the tcp by the square of how far the tcp moved since the last tick too:
  nothing moves the objects but the gripper, and one it carries moves as far as it does;
- a sighting (in-view logit over MIN_LOGIT, its point inside FOV_MARGIN of the frustum) is a
  measurement of the world position (tcp pose @ head's tcp-frame point) whose noise grows with
  the distance: NOISE_AT_40CM_M x (d / 0.4 m) ** NOISE_POWER, at least NOISE_FLOOR_M. Measured
  with the keypoint head on held-out demonstration frames: 0.2 cm within 30 cm, 2.1-2.7 cm at
  30-50 cm, 12-14 cm at 50-80 cm;
- a sighting further from the remembered position than GATE standard deviations (of the
  memory and the sighting together) is another object taken for this one, and is ignored (a
  tracker's validation gate): in closed loop, with the cup just put in the box, the head placed
  the nut on the cup with a logit of 5, 80 cm from where it lay, and the learner went back for
  the cup.
Its output has the layout of `encoder.located_features` (the objects' tcp-frame positions, then
the head's in-view logits), the remembered positions in place of the sighted ones, so anchors and
normalization read it unchanged. Training runs it over each recording (`remember`) and replay
runs the same step in `ObjectMemorySystem`: the policy reads the same function of its images in
both.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from hmlfd.errors import HmlfdError
from hmlfd.kinematics.poses import quaternion_matrices
from hmlfd.learning.encoder import FEATURES
from hmlfd.world.geometry import OBJECTS, object_frames, object_symmetries
from hmlfd.learning.recurrent import LOCATED_SIZE

PROCESS_STD_M = 0.01
MIN_LOGIT = 3.0
FOV_MARGIN = 0.9
NOISE_AT_40CM_M = 0.024
NOISE_POWER = 4
NOISE_FLOOR_M = 0.002
GATE = 4.0
CARRY_RADIUS_M = 0.15
MIN_PRIOR_STD_M = 0.05


class ObjectMemory:
    """The filter for `n` objects. `prior_mean` (n, 3) world (m), `prior_std` (n,) m,
    `X_TcpCamera` the left camera in the tcp frame (4 x 4), `tan_half_fov` its half field of view,
    `process_std` how far (m, 1 std) an object may have moved unseen per tick."""

    def __init__(self, prior_mean, prior_std, X_TcpCamera, tan_half_fov: float, process_std: float = PROCESS_STD_M):
        self.prior_mean = np.asarray(prior_mean, dtype=np.float64).reshape(-1, 3)
        self.n = len(self.prior_mean)
        self.prior_std = np.asarray(prior_std, dtype=np.float64).reshape(self.n)
        X = np.asarray(X_TcpCamera, dtype=np.float64).reshape(4, 4)
        self._R_TC, self._p_TC = X[:3, :3], X[:3, 3]
        self.tan_half_fov = float(tan_half_fov)
        self.process_std = float(process_std)
        if not (np.all(np.isfinite(self.prior_mean)) and np.all(self.prior_std > 0) and self.tan_half_fov > 0
                and self.process_std > 0):
            raise HmlfdError("an object memory needs a finite prior, a positive spread, field of view and process std")

    # the bundle keeps it as plain numbers: prior means (3 n), spreads (n), tan of the half fov,
    # the process std; a bundle of 4 n + 1 numbers is older and was trained with PROCESS_STD_M
    def to_vector(self) -> tuple:
        return (*self.prior_mean.ravel(), *self.prior_std, self.tan_half_fov, self.process_std)

    @classmethod
    def from_vector(cls, vector, X_TcpCamera) -> "ObjectMemory":
        v = np.asarray(vector, dtype=np.float64)
        n = (len(v) - 1) // 4
        if n < 1 or len(v) not in (4 * n + 1, 4 * n + 2):
            raise HmlfdError(f"an object memory is 4 n + 2 numbers (4 n + 1 before its process std), got {len(v)}")
        return cls(v[:3 * n], v[3 * n:4 * n], X_TcpCamera, v[4 * n], v[4 * n + 1] if len(v) == 4 * n + 2 else PROCESS_STD_M)

    @classmethod
    def fit(cls, object_poses_at_start: np.ndarray, n: int, X_TcpCamera, tan_half_fov: float,
            process_std: float = PROCESS_STD_M, models: tuple = OBJECTS) -> "ObjectMemory":
        """The prior from (episodes, 7 x objects) first-frame poses (their `models` in order): each object's mean located_at
        point and the spread of its x and y (at least MIN_PRIOR_STD_M: a few demonstrations do not
        say more)."""
        starts = np.asarray(object_poses_at_start, dtype=np.float64)
        if starts.ndim != 2 or len(starts) < 1 or starts.shape[1] < 7 * n:
            raise HmlfdError(f"an object memory's prior needs the first poses (7 x {n}) of 1 or more episodes, "
                             f"got shape {starts.shape}")
        points, _ = object_frames(starts[:, :7 * n], object_symmetries(tuple(models[:n])))  # (episodes, n, 3)
        spread = np.sqrt(points[..., :2].var(axis=0).mean(axis=1))
        return cls(points.mean(axis=0), np.maximum(spread, MIN_PRIOR_STD_M), X_TcpCamera, tan_half_fov, process_std)

    def initial(self) -> np.ndarray:
        """The filter's state: each object's mean (3 n), its variance (n), and the tcp's position
        at the last tick (3; NaN before the first)."""
        return np.concatenate([self.prior_mean.ravel(), self.prior_std ** 2, np.full(3, np.nan)])

    def step(self, state: np.ndarray, located: np.ndarray, ee_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One tick: (the state after it, the located row with remembered positions), from the
        state before, the head's located row (4 n) and the tcp pose (7)."""
        n = self.n
        located = np.asarray(located, dtype=np.float64)
        R_WT = quaternion_matrices(np.asarray(ee_pose[3:], dtype=np.float64)[None])[0]
        p_WT = np.asarray(ee_pose[:3], dtype=np.float64)
        last = state[4 * n:4 * n + 3]
        mean, var = state[:3 * n].reshape(n, 3).copy(), state[3 * n:4 * n] + self.process_std ** 2
        if np.all(np.isfinite(last)):  # not the first tick
            carried = np.linalg.norm(mean - last, axis=1) < CARRY_RADIUS_M
            var[carried] += float(np.sum((p_WT - last) ** 2))
        for k in range(n):
            p_T = located[3 * k:3 * k + 3]
            p_C = self._R_TC.T @ (p_T - self._p_TC)
            reach = FOV_MARGIN * self.tan_half_fov * p_C[2]
            if not (located[3 * n + k] > MIN_LOGIT and p_C[2] > 0.02 and abs(p_C[0]) < reach and abs(p_C[1]) < reach):
                continue
            noise = max(NOISE_AT_40CM_M * (np.linalg.norm(p_C) / 0.4) ** NOISE_POWER, NOISE_FLOOR_M) ** 2
            innovation = R_WT @ p_T + p_WT - mean[k]
            if innovation @ innovation > GATE ** 2 * (var[k] + noise):
                continue  # where the object cannot be: the head took something else for it
            gain = var[k] / (var[k] + noise)
            mean[k] += gain * innovation
            var[k] *= 1.0 - gain
        remembered = (mean - p_WT) @ R_WT  # R_WT^T (p_WO - p_WT), row by row
        return np.concatenate([mean.ravel(), var, p_WT]), np.concatenate([remembered.ravel(), located[3 * n:]])

    def remember(self, located: np.ndarray, ee_pose: np.ndarray) -> np.ndarray:
        """(T, 4 n) a recording's located rows -> (T, 4 n) the same with remembered positions."""
        state, out = self.initial(), np.empty((len(located), LOCATED_SIZE * self.n))
        for t in range(len(located)):
            state, out[t] = self.step(state, located[t], ee_pose[t])
        return out


class ObjectMemorySystem(LeafSystem):
    """features (the encoder's: 256 visual, then the located rows), ee_pose (7) -> features, the
    located rows' positions remembered (ObjectMemory.step). The filter's state is discrete state,
    stored at each tick (`period`); the output is the step from the stored state and the inputs
    now, so a controller that samples at the same ticks reads what training computed."""

    def __init__(self, memory: ObjectMemory, period: float = 0.1):
        super().__init__()
        self._memory = memory
        size = FEATURES + LOCATED_SIZE * memory.n
        self.DeclareVectorInputPort("features", size)
        self.DeclareVectorInputPort("ee_pose", 7)
        self._state = self.DeclareDiscreteState(BasicVector(memory.initial()))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("features", size, self._calc)

    def _step(self, context):
        features = self.get_input_port(0).Eval(context)
        state = context.get_discrete_state(self._state).get_value()
        return features, self._memory.step(state, features[FEATURES:], self.get_input_port(1).Eval(context))

    def _update(self, context, discrete_state):
        _, (state, _) = self._step(context)
        discrete_state.get_mutable_vector(self._state).SetFromVector(state)

    def _calc(self, context, output):
        features, (_, located) = self._step(context)
        output.SetFromVector(np.concatenate([features[:FEATURES], located]))
