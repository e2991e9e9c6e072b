"""evaluate_grasping: executed grasps, one per pile, for the GPN skill and three baselines on
the same piles, in the same run.

  gpn            the grasp skill (GraspProposalSystem on the overhead depth image, wired in the diagram)
  random_image   what a system without the network does: a random pixel of the heap in the same
                 depth image, a random yaw, the tcp a grasp's depth below that surface (image only)
  random_object  privileged: a random object in the bin, tcp on its true centre of mass, random yaw
  oracle         the flattest ground-truth usable grasp point (the labels the GPN learns from)

Piles are generated from seeds (pile i: seed S + i; use seeds never used in training) or read
from a pile dataset (--piles FILE, e.g. held-out piles from generate_piles.py).
"""

import re
import sys
import time
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from tqdm import tqdm

from hmlfd.cli import ArgumentParser, non_negative_int, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable, write_text_atomically
from hmlfd.grasping.generate import pile_record
from hmlfd.grasping.labels import depth_points, grasp_geometry, usable
from hmlfd.grasping.pick import (DEFAULT_PICK_SCENARIO, build_pick_diagram, load_pick_scenario, pick_start_context,
                                 pile_in_pick_world, run_pick)
from hmlfd.grasping.pile_dataset import load_pile, read_pile_file
from hmlfd.grasping.piles import build_pile_diagram, model_top
from hmlfd.grasping.proposal import load_skill
from hmlfd.parallel import add_fanout_arguments, worker_pool
from hmlfd.world.geometry import top_down_grasp
from hmlfd.resume import ResumableRun, fingerprint, text_fingerprint
from hmlfd.viewer import add_meshcat_arguments, meshcat_from_args

METHODS = ("gpn", "random_image", "random_object", "oracle")
BASELINES = METHODS[1:]
RENAMED = {"random": "random_object"}  # the method's name before the image-only baseline came
HEAP_HEIGHT = 0.005  # m above the bin floor: a depth pixel higher than this is on the heap ...
HEAP_WALL_MARGIN = 0.005  # ... if it lies this far inside the walls (their inner faces are not heap)
DEFAULT_SEED = 900_000  # far from the training seeds the docs use (0 and up)


def make_parser():
    p = ArgumentParser(
        prog="evaluate_grasping.py",
        description="Execute one grasp per pile with the UR10 + RG2 in physics, for the GPN grasp skill and, on the "
        "same piles, three baselines: random_image (a random heap pixel of the same depth image), random_object (a "
        "random object's true centre) and oracle (the best labelled grasp). A grasp succeeds when an object is lifted at least 10 cm "
        "and still held after 1 s (diagrams/pick.yaml).",
        epilog="Example: evaluate_grasping.py --object nut --skill skills --num-piles 50 --seed 900000 --workers 2",
    )
    p.add_argument("--object", required=True, help="object kind, e.g. cup or nut")
    p.add_argument("--skill", type=Path,
                   help="grasp skill library (with <object>/gpn.pt) or one skill folder, as train_gpn.py --out writes "
                   "(needed for the gpn method)")
    p.add_argument("--num-piles", type=positive_int, default=50, help="piles, one grasp per method each (default 50)")
    p.add_argument("--seed", type=non_negative_int, default=DEFAULT_SEED,
                   help=f"seed of the first generated pile (default {DEFAULT_SEED}); use seeds never used in training")
    p.add_argument("--piles", type=Path, help="take the piles from this pile dataset instead of generating them")
    p.add_argument("--scenario", type=Path, default=DEFAULT_PICK_SCENARIO, help="pick scenario YAML")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    add_fanout_arguments(p)
    p.add_argument("--html", type=Path, help="save the first pile's GPN pick as a MeshCat HTML replay")
    add_meshcat_arguments(p)
    p.add_argument("--out", type=Path, help="also write the JSON summary to this file, rewritten after every finished "
                   "pile (complete: false until the last), so that a stopped run can go on with --resume")
    p.add_argument("--resume", type=Path, metavar="FILE", help="go on with the stopped run whose --out this was: its "
                   "finished piles are kept, the rest are run, and FILE (or --out) gets the whole; refused if the "
                   "arguments, piles, scenario or skill differ")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


class PileEvaluator:
    """The pile generator and the two pick diagrams (GPN wired in; grasp given), built once."""

    def __init__(self, scenario_path: Path, object_name: str, skill: Path | None, methods, meshcat=None):
        scenario, pile_scenario = load_pick_scenario(scenario_path)
        self.object_name, self.methods = object_name, tuple(methods)
        self.piles = build_pile_diagram(pile_scenario, object_name)  # checks the object name
        self.with_skill = (build_pick_diagram(scenario, pile_scenario, object_name, skill, meshcat)
                           if "gpn" in self.methods else None)
        self.given = (build_pick_diagram(scenario, pile_scenario, object_name)
                      if set(self.methods) - {"gpn"} else None)
        points = self.piles.grasp_points
        # how far below an object's top its grasps are, as modelled (nut 8 mm, cup 40 mm)
        self.grasp_depth = model_top(self.piles) - float(np.median(np.asarray(points.pairs())[..., 2]))

    def evaluate(self, pile: dict, X_WBin_pile: RigidTransform, record_meshcat=False) -> dict:
        """One pick per method on one pile record (generated or loaded)."""
        out = {"seed": int(pile["seed"])}
        for method in self.methods:
            pd = self.with_skill if method == "gpn" else self.given
            poses = pile_in_pick_world(pd, pile["poses"], X_WBin_pile)
            if method == "gpn":
                result = run_pick(pd, poses, record_meshcat=record_meshcat)
            else:
                seed = int(pile["seed"])
                if method == "random_image":
                    depth, X_WC, K = overhead_view(pd, poses)
                    grasp = random_image_grasp(depth, X_WC, K, pd.X_WBin, pd.pile_scenario.bin_inner_half_size,
                                               pd.pile_scenario.bin_floor_height, self.grasp_depth, seed)
                elif method == "random_object":
                    grasp = random_object_grasp(pd, poses, pile["in_bin"], seed)
                else:
                    grasp = oracle_grasp(poses, pile["usable"], pile["free"], self.piles.grasp_points.pairs(),
                                         X_WBin_pile, pile["poses"])
                if grasp is None:
                    why = "no heap in the depth image" if method == "random_image" else "no collision-free grasp point in the pile"
                    out[method] = {"success": False, "message": why, "wall_s": 0.0}
                    continue
                result = run_pick(pd, poses, grasp)
            out[method] = {"success": result.success, "message": result.message, "score": result.score,
                           "grasp": np.round(result.grasp_pose[:3, 3], 4).tolist(), "wall_s": round(result.wall_time, 2)}
        return out


def overhead_view(pd, poses: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth (H, W), X_WC 4x4, K 3x3): the pick station's overhead depth image of the pile
    `poses`, the arm at home, as the GPN sees it when a pick starts."""
    context = pick_start_context(pd, poses)
    station_context = pd.station.GetMyContextFromRoot(context)
    camera = pd.station_scenario.station.cameras[0]
    depth = np.array(pd.station.GetOutputPort(camera.depth_port).Eval(station_context).data)[..., 0]
    X_WB = pd.station.GetOutputPort(f"{camera.config.name}_pose").Eval(station_context)
    X_WC = (X_WB @ camera.config.X_BD.GetDeterministicValue()).GetAsMatrix4()
    K = np.array(camera.config.MakeCameras()[1].core().intrinsics().intrinsic_matrix())
    return depth, X_WC, K


def random_image_grasp(depth: np.ndarray, X_WC: np.ndarray, K: np.ndarray, X_WBin: RigidTransform, inner_half_size,
                       floor_height: float, grasp_depth: float, seed: int) -> RigidTransform | None:
    """The image-only baseline, what a system without the network does: a random pixel of the
    heap (a depth point HEAP_WALL_MARGIN inside the bin's walls and more than HEAP_HEIGHT above
    its floor), a random yaw, and the tcp `grasp_depth` below that surface. It reads the image
    and where the camera and the bin are, never an object's pose. None: the image shows no heap."""
    rng = np.random.default_rng([seed, 4])
    depth = np.asarray(depth, dtype=float)
    finite = np.isfinite(depth)
    p_W = depth_points(np.where(finite, depth, 0.0), X_WC, K)
    p_B = (p_W - X_WBin.translation()) @ X_WBin.rotation().matrix()  # in the bin's frame
    inside = np.all(np.abs(p_B[:, :2]) < np.asarray(inner_half_size) - HEAP_WALL_MARGIN, axis=1)
    heap = finite.ravel() & inside & (p_B[:, 2] > floor_height + HEAP_HEIGHT)
    if not heap.any():
        return None
    p = p_W[int(rng.choice(np.flatnonzero(heap)))] - [0.0, 0.0, grasp_depth]
    R = RotationMatrix.MakeZRotation(rng.uniform(0, np.pi)) @ RotationMatrix.MakeXRotation(np.pi)
    return RigidTransform(R, p)


def random_object_grasp(pd, poses: list, in_bin: np.ndarray, seed: int) -> RigidTransform:
    """The privileged random baseline: a random object in the bin, tcp on its true centre of
    mass, random yaw."""
    rng = np.random.default_rng([seed, 3])
    candidates = np.flatnonzero(in_bin)
    if len(candidates) == 0:
        raise HmlfdError(f"pile {seed} has no object in the bin")
    k = int(rng.choice(candidates))
    p = np.ravel(poses[k] @ pd.objects[k].default_com())
    R = RotationMatrix.MakeZRotation(rng.uniform(0, np.pi)) @ RotationMatrix.MakeXRotation(np.pi)
    return RigidTransform(R, p)


def oracle_grasp(poses: list, usable_grasps: np.ndarray, free: np.ndarray, pairs: np.ndarray, X_WBin_pile,
                 poses7) -> RigidTransform | None:
    """The oracle: of the usable labelled grasp points (cubes free, near-horizontal, the open
    fingers' way down clear), the one whose fingertip axis is nearest horizontal (a tilted object
    deflects straight-down fingers). A pile with none falls back to the grasps whose cubes are free
    and near-horizontal, where a finger may yet push a light neighbour aside."""
    geometry = grasp_geometry(poses7, pairs, X_WBin_pile)
    candidates = usable_grasps if usable_grasps.any() else usable(free, geometry)
    if not candidates.any():
        return None
    n, g = min(zip(*np.nonzero(candidates)), key=lambda ng: geometry.tilts[ng[0], ng[1]])
    a, b = pairs[g]
    return top_down_grasp(poses[n], a, b)


_WORKER = None


def _init_worker(scenario_path, object_name, skill, methods, pile_source):
    global _WORKER
    _WORKER = (PileEvaluator(Path(scenario_path), object_name, skill and Path(skill), methods), pile_source)


def _worker_evaluate(job):
    evaluator, pile_source = _WORKER
    return _evaluate_job(evaluator, pile_source, job)


def _evaluate_job(evaluator: PileEvaluator, pile_source, job, record_meshcat=False):
    """`job`: a seed to generate, or a pile name of `pile_source` = (pile file, its bin pose 4x4)."""
    if pile_source is None:
        pile = pile_record(evaluator.piles, job)
        X_WBin_pile = evaluator.piles.bin_pose
    else:
        pile = load_pile(pile_source[0], job)
        X_WBin_pile = RigidTransform(np.asarray(pile_source[1]))
    return {"job": job, **evaluator.evaluate(pile, X_WBin_pile, record_meshcat)}


def _reason(message: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"\[[^\]]*\]", "", message)).strip() or "success"


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if renamed := sorted(set(methods) & set(RENAMED)):
        raise HmlfdError(f"--methods: {', '.join(f'{m} is now called {RENAMED[m]}' for m in renamed)}")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or not methods:
        raise HmlfdError(f"--methods: unknown {unknown or 'empty'}; choose from {', '.join(METHODS)}")
    for path, option in ((args.html, "--html"), (args.out, "--out"), (args.resume, "--resume")):
        if path:
            check_writable(path, option)
    pick_scenario, pile_scenario = load_pick_scenario(args.scenario)
    if args.object not in pile_scenario.pile.counts:
        known = ", ".join(sorted(pile_scenario.pile.counts))
        raise HmlfdError(f"unknown object {args.object!r} (the pile scenario knows: {known})")
    if "gpn" in methods:
        if args.skill is None:
            raise HmlfdError("--skill is needed for the gpn method (or leave gpn out of --methods)")
        # a missing or mismatched skill fails now, not in a worker; its training piles go in the JSON
        train_piles = load_skill(args.skill, args.object)[3].get("metrics", {}).get("train_piles")
    else:
        train_piles = None
    if args.piles is not None:
        info = read_pile_file(args.piles)
        if info["attrs"]["object"] != args.object:
            raise HmlfdError(f"--piles {args.piles} holds {info['attrs']['object']} piles, not {args.object}")
        if len(info["piles"]) < args.num_piles:
            raise HmlfdError(f"--piles {args.piles} has {len(info['piles'])} piles, --num-piles asks for {args.num_piles}")
        jobs = info["piles"][:args.num_piles]
        pile_source = (args.piles, np.asarray(info["attrs"]["bin_pose"]))
    else:
        jobs = list(range(args.seed, args.seed + args.num_piles))
        pile_source = None

    identity = {"object": args.object, "methods": methods, "num_piles": args.num_piles, "seed": args.seed,
                "piles": fingerprint(args.piles), "scenario": text_fingerprint(repr((pick_scenario, pile_scenario))),
                "skill": fingerprint(args.skill) if "gpn" in methods else None}
    run = ResumableRun(identity, "piles", lambda r: r["job"], args.out, args.resume)
    pending = run.pending(jobs)
    if run.finished:
        print(f"resuming {args.resume}: {len(jobs) - len(pending)} of {len(jobs)} piles already finished")
    meshcat = meshcat_from_args(args, needed=args.html is not None)
    start = time.perf_counter()
    evaluator = PileEvaluator(args.scenario, args.object, args.skill, methods, meshcat)
    interrupted = False

    def document() -> dict:
        summary = summarize(run.records(jobs), methods, args.object, time.perf_counter() - start)
        return summary if train_piles is None else {**summary, "skill_train_piles": train_piles}

    def finished(result: dict) -> None:
        run.add(result)
        run.save({**document(), "complete": False})
        _progress(bar, run.records(jobs), methods)

    bar = tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc=f"{args.object} picks", unit="pile",
               dynamic_ncols=True)
    try:
        if args.workers == 1 or not pending:
            for k, job in enumerate(pending):
                finished(_evaluate_job(evaluator, pile_source, job, record_meshcat=(k == 0 and meshcat is not None)))
        else:
            initargs = (str(args.scenario), args.object, args.skill and str(args.skill), methods, pile_source)
            with worker_pool(args.workers, _init_worker, initargs) as pool:
                for result in pool.imap(_worker_evaluate, pending):
                    finished(result)
            if meshcat is not None and "gpn" in methods:  # the replay, in this process
                _evaluate_job(evaluator, pile_source, pending[0], record_meshcat=True)
    except KeyboardInterrupt:  # Ctrl-C or kill: report the piles finished so far
        interrupted = True
        if not run.finished:
            raise
    finally:
        bar.close()
    if meshcat is not None and not interrupted and pending:
        write_text_atomically(args.html, meshcat.StaticHtml())

    results = run.records(jobs)
    summary = run.with_identity(document())
    summary["complete"] = len(results) == len(jobs)
    if interrupted:
        summary["interrupted_after"] = len(results)
        print(f"interrupted: {len(results)} of {len(jobs)} piles evaluated"
              + (f"; go on with --resume {run.out} (the same arguments)" if run.out else ""), file=sys.stderr)
    if args.html and not interrupted and pending:
        summary["html"] = str(args.html)
    run.save(summary)
    print(report(summary, methods))
    if args.json:
        print_json(summary)
    return 0


def _progress(bar, results, methods):
    bar.update(1)
    bar.set_postfix({m: f"{sum(r[m]['success'] for r in results)}/{len(results)}" for m in methods})


def summarize(results: list, methods, object_name: str, wall: float) -> dict:
    n = len(results)
    per_method = {}
    for m in methods:
        ok = [r[m]["success"] for r in results]
        reasons = {}
        for r in results:
            if not r[m]["success"]:
                key = _reason(r[m]["message"])
                reasons[key] = reasons.get(key, 0) + 1
        per_method[m] = {"successes": int(sum(ok)), "success_rate": float(np.mean(ok)) if n else 0.0,
                         "failures": reasons, "mean_wall_s": float(np.mean([r[m]["wall_s"] for r in results]))}
    summary = {"object": object_name, "n": n, "methods": per_method, "wall_s": round(wall, 1),
               "piles": results, "baselines": {m: per_method[m]["success_rate"] for m in BASELINES
                                               if m in per_method}}
    if "gpn" in per_method:
        summary["success_rate"] = per_method["gpn"]["success_rate"]
    return summary


def report(summary: dict, methods) -> str:
    lines = [f"{summary['n']} {summary['object']} piles, one executed grasp per method each ({summary['wall_s']:.0f} s):"]
    for m in methods:
        s = summary["methods"][m]
        why = ", ".join(f"{k}: {v}" for k, v in sorted(s["failures"].items(), key=lambda kv: -kv[1])) or "-"
        lines.append(f"  {m:<7} {s['successes']:>3}/{summary['n']:<3} {s['success_rate']:6.1%}   failures: {why}")
    return "\n".join(lines)


def cli() -> None:
    run(main)
