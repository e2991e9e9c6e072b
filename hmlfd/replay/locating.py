"""How well a vision policy's locating head does in closed loop, judged from the true poses.

Offline, training reports the head's error on held-out demonstration frames
(`train_policy.location_errors`). In closed loop the arm reaches views no demonstration shows,
and the head's error there is what the policy aims with. `LocatingErrorMonitor` sits beside the
TaskMonitor, on the judge's side: at each 10 Hz tick it compares where the head puts each
object (the encoder's located features, in the tcp frame) with where the object is (the
station's true poses, which it reads for scoring only and feeds to nothing), over the ticks the
object lies in the left camera's field of view. `summary` gives, per object, the mean error
over those ticks, the same within NEAR_RANGE_M of the camera, and the length of the mean error
vector there (the episode's bias, the part the privileged diagnostic tolerates least).

With `every_tick`, it scores every tick, in view or not: the object memory's output
(learning/object_memory.py), which must say where an object is while no camera sees it.
"""

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from hmlfd.learning.encoder import FEATURES
from hmlfd.world.geometry import NEAR_RANGE_M, OBJECTS, POSE_SIZE, object_locations

STATS = 7  # per object: ticks seen, sum of |error| seen, ticks near, sum of |error| near, sum of error near (3)


class LocatingErrorMonitor(LeafSystem):
    """Inputs: features (the encoder's output: 256 visual features, then `located` objects'
    tcp-frame xyz and their in-view logits), ee_pose (7), object_poses (7 per object, true).
    The running sums live in discrete state; `summary(context)` reads them."""

    def __init__(self, located: int, X_TcpCamera, tan_half_fov: float, period: float = 0.1, every_tick: bool = False,
                 models: tuple = OBJECTS):
        """`models`: of the station's object_poses, in its order (the bundle's objects)."""
        super().__init__()
        self._located, self._every_tick = int(located), bool(every_tick)
        self._models = tuple(models)
        self._X_TcpCamera = RigidTransform(np.asarray(X_TcpCamera, dtype=float).reshape(4, 4))
        self._X_CameraTcp = self._X_TcpCamera.inverse()
        self._tan = float(tan_half_fov)
        self.DeclareVectorInputPort("features", FEATURES + 4 * self._located)
        self.DeclareVectorInputPort("ee_pose", 7)
        self.DeclareVectorInputPort("object_poses", POSE_SIZE * len(self._models))
        self._sums = self.DeclareDiscreteState(STATS * self._located)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)

    def _update(self, context, discrete_state):
        sums = context.get_discrete_state(self._sums).get_value().reshape(self._located, STATS).copy()
        features = self.get_input_port(0).Eval(context)
        ee = np.asarray(self.get_input_port(1).Eval(context))[None]
        poses = np.asarray(self.get_input_port(2).Eval(context))[None]
        truth, seen = object_locations(ee, poses[:, :POSE_SIZE * self._located], self._X_TcpCamera, self._tan,
                                       self._models)
        located_tcp = np.asarray(features[FEATURES:FEATURES + 3 * self._located]).reshape(self._located, 3)
        for k in range(self._located):
            if not (seen[0, k] or self._every_tick):
                continue
            error = self._X_CameraTcp @ located_tcp[k] - truth[0, k]
            length = float(np.linalg.norm(error))
            sums[k, 0] += 1
            sums[k, 1] += length
            if np.linalg.norm(truth[0, k]) < NEAR_RANGE_M:
                sums[k, 2] += 1
                sums[k, 3] += length
                sums[k, 4:7] += error
        discrete_state.get_mutable_vector(self._sums).SetFromVector(sums.ravel())

    def summary(self, context) -> dict:
        """Per object: ticks seen and near, the mean error (cm) over each, and the near bias (cm),
        None where there were no such ticks."""
        sums = context.get_discrete_state(self._sums).get_value().reshape(self._located, STATS)
        out = {}
        for k, name in enumerate(self._models[:self._located]):
            seen, near = int(sums[k, 0]), int(sums[k, 2])
            out[name] = {
                "ticks_seen": seen, "ticks_near": near,
                "error_cm": round(100 * sums[k, 1] / seen, 2) if seen else None,
                "near_error_cm": round(100 * sums[k, 3] / near, 2) if near else None,
                "near_bias_cm": round(100 * float(np.linalg.norm(sums[k, 4:7] / near)), 2) if near else None,
            }
        return out
