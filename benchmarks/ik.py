#!/usr/bin/env python3
"""IK solvers side by side on the same random reachable UR10 poses (flange in the base frame):
ur-analytic-ik (closed form, all branches), Drake InverseKinematics + SNOPT from a random seed
(with and without restarts) and trac-IK (pytracik, the thesis' solver). A solve counts when
the returned joints reach the pose within 0.1 mm and 1 mrad. Times are per call, wall clock."""

import argparse
import json
import time

import numpy as np
import ur_analytic_ik
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import SnoptSolver

from hmlfd import MODELS_DIR
from hmlfd.world.models import make_parser

URDF = MODELS_DIR / "ur10" / "ur10.urdf"
POS_TOL, ANG_TOL = 1e-4, 1e-3
LOWER = np.array([-np.pi, -np.pi, -np.pi, -np.pi, -np.pi, -np.pi])
UPPER = -LOWER


def reached(q, T) -> bool:
    if q is None or not np.all(np.isfinite(q)):
        return False
    F = ur_analytic_ik.ur10.forward_kinematics(*map(float, q))
    dp = np.linalg.norm(F[:3, 3] - T[:3, 3])
    dR = np.arccos(np.clip((np.trace(F[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1))
    return dp < POS_TOL and dR < ANG_TOL


def bench(name, solve, poses, seeds):
    times, ok = [], 0
    for T, seed in zip(poses, seeds):
        t0 = time.perf_counter()
        q = solve(T, seed)
        times.append(time.perf_counter() - t0)
        ok += any(reached(s, T) for s in q) if isinstance(q, list) else reached(q, T)
    t = np.array(times) * 1e3
    return {"solve_rate": ok / len(poses), "mean_ms": float(t.mean()), "median_ms": float(np.median(t))}


def analytic(T, seed):
    return ur_analytic_ik.ur10.inverse_kinematics(np.ascontiguousarray(T))  # all branches


class DrakeSnopt:
    def __init__(self, restarts, rng):
        self.plant = MultibodyPlant(0.0)
        make_parser(self.plant).AddModels(str(URDF))
        self.plant.WeldFrames(self.plant.world_frame(), self.plant.GetFrameByName("base_link"))
        self.plant.Finalize()
        self.context = self.plant.CreateDefaultContext()
        self.tool0 = self.plant.GetFrameByName("tool0")
        self.solver = SnoptSolver()
        self.restarts, self.rng = restarts, rng

    def __call__(self, T, seed):
        X = RigidTransform(T)
        for attempt in range(self.restarts + 1):
            ik = InverseKinematics(self.plant, self.context)
            p = X.translation()
            ik.AddPositionConstraint(self.tool0, np.zeros(3), self.plant.world_frame(), p - POS_TOL / 4, p + POS_TOL / 4)
            ik.AddOrientationConstraint(self.tool0, RotationMatrix(), self.plant.world_frame(), X.rotation(), ANG_TOL / 4)
            guess = seed if attempt == 0 else self.rng.uniform(LOWER, UPPER)
            result = self.solver.Solve(ik.prog(), guess)
            if result.is_success():
                return result.GetSolution(ik.q())
        return None


class TracIk:
    def __init__(self):
        import pytracik

        self.m = pytracik
        self.solver = pytracik.TRAC_IK("base_link", "tool0", URDF.read_text(), 0.005, 1e-5, pytracik.SolveType.Speed)

    def __call__(self, T, seed):
        quat = RotationMatrix(T[:3, :3]).ToQuaternion()
        r = self.m.ik(self.solver, seed, *T[:3, 3], quat.x(), quat.y(), quat.z(), quat.w())
        return np.asarray(r[1:]) if len(r) == 7 and r[0] > 0 else None


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--num-poses", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a small size: 200 poses (a test runs it)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.num_poses = 200
    rng = np.random.default_rng(args.seed)
    joints = rng.uniform(LOWER, UPPER, (args.num_poses, 6))
    poses = [ur_analytic_ik.ur10.forward_kinematics(*q) for q in joints]
    seeds = rng.uniform(LOWER, UPPER, (args.num_poses, 6))  # one random start per pose, shared
    solvers = {"ur_analytic": analytic, "drake_snopt": DrakeSnopt(0, np.random.default_rng(1)),
               "drake_snopt_restarts": DrakeSnopt(5, np.random.default_rng(1))}
    try:
        solvers["trac_ik"] = TracIk()
    except ImportError:
        print("trac_ik: pytracik is not installed (pip install -e .[bench]); skipped")
    results = {}
    print(f"{args.num_poses} random reachable poses; solved = within {POS_TOL * 1e3:.1f} mm and {ANG_TOL * 1e3:.0f} mrad")
    print(f"{'solver':24s} {'solve rate':>10s} {'mean ms':>9s} {'median ms':>10s}")
    for name, solve in solvers.items():
        r = bench(name, solve, poses, seeds)
        results[name] = r
        print(f"{name:24s} {r['solve_rate']:10.1%} {r['mean_ms']:9.3f} {r['median_ms']:10.3f}", flush=True)
    base = results["ur_analytic"]["mean_ms"]
    for name, r in results.items():
        r["mean_time_vs_ur_analytic"] = r["mean_ms"] / base
    if args.json:
        print(json.dumps({"num_poses": args.num_poses, "solvers": results}, sort_keys=True))


if __name__ == "__main__":
    main()
