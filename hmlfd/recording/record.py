"""record_demonstrations: ask for N successful demonstrations of a task (task 2 by default, any
task file with --task) and store them.

Attempt k uses seed S + k. A failed attempt (an IK target out of reach, a step predicate that
does not hold, a timeout) is reported and the next seed is tried, up to --max-attempts
(default 2N + 5) attempts in all.

With --workers K, K episodes run at once on Ray (hmlfd/parallel.py; --ray-address joins a
cluster). The driver alone writes the file. Results are taken in seed order,
and a seed is started only when the sequential run would start it too. So the dataset, the
attempts and the summary are the same for any K.
"""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hmlfd.cli import ArgumentParser, non_negative_float, non_negative_int, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable, write_text_atomically
from hmlfd.parallel import add_fanout_arguments, worker_pool
from hmlfd.recording.dataset import append_episode, read_dataset_info
from hmlfd.world.episodes import sample_episode
from hmlfd.recording.episode import build_record_diagram, run_episode
from hmlfd.viewer import add_meshcat_arguments, meshcat_from_args
from hmlfd.world.scenario import (
    add_scenario_arguments, check_scenario, scenario_from_args, scenario_from_yaml, scenario_to_yaml)


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="record_demonstrations.py",
        description="Record scripted demonstrations of a task (by default task 2: pick the cup, place it in "
        "the box, pick the nut, drop it in the cup, pick the cup with the nut, place it on the table; any "
        "task file with --task, docs/tasks.md) into an HDF5 dataset laid out like robomimic.",
        epilog="Attempt k uses seed S + k. A failed attempt is reported with its reason and retried with "
        "the next seed, up to --max-attempts. Each finished episode is written atomically, so an interrupted "
        "run keeps every episode it finished. Exit status: 0 when all N were recorded, 1 when it gave up, "
        "2 on bad input. Example: record_demonstrations.py --num-demos 20 --seed 0 --out demos.h5 --workers 2 --json",
    )
    p.add_argument("--num-demos", type=positive_int, required=True, help="successful demonstrations wanted")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the first attempt (default 0)")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    add_scenario_arguments(p)
    p.add_argument("--max-attempts", type=positive_int, help="give up after this many attempts (default 2N + 5)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true",
                      help="go on with an existing dataset of the same scenario: its episodes of seeds S and up "
                      "count towards N and attempts go on after the last of them (the same command again "
                      "finishes a stopped run; a --seed past them adds N more)")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing file (at the first finished episode)")
    p.add_argument("--html", type=Path, help="save the MeshCat playback of the first demonstration as static HTML")
    add_meshcat_arguments(p, live="the demonstrations")
    add_fanout_arguments(p, what="episodes simulated at once, in worker processes")
    p.add_argument("--command-noise", type=non_negative_float, metavar="RAD",
                   help="DART-style perturbation of the executed joint commands in free-space moves (std, "
                   "rad); the dataset stores the clean plan (default: the scenario's, 0)")
    p.add_argument("--approach-jitter", type=non_negative_float, metavar="M",
                   help="move the point above each grasp and release sideways by up to this much (m), so "
                   "that descents come in at a slant and show a learner how to steer in (default: the "
                   "scenario's, 0)")
    p.add_argument("--container-shift", type=non_negative_float, metavar="M",
                   help="once the task's first drop into an object is done (task 2: the nut into the cup), "
                   "move that container with what is in it sideways by M/2 to M (m, random direction, kept "
                   "inside what holds it), so that the next pick is seen to follow it (default: the "
                   "scenario's, 0)")
    p.add_argument("--joint-limit-set", metavar="NAME",
                   help="teach with this one of the scenario's joint-limit sets only (one wrist branch), "
                   "not a random one per episode")
    p.add_argument("--grasp-choices", type=positive_int, metavar="N",
                   help="pick at random among the N cheapest grasp candidates (default: the scenario's, 3); "
                   "1 makes the grasp a function of the object's pose")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def teacher_scenario(scenario, args):
    """The scenario with the teacher set by --command-noise, --approach-jitter, --container-shift,
    --joint-limit-set, --grasp-choices.
    A policy learns from demonstrations by regression, so a teacher whose choice between two
    motions is not visible in the images (which wrist branch, which of three grasps) teaches it
    their average; these flags take such choices away."""
    demo = scenario.demonstrator
    if args.command_noise is not None:
        demo = replace(demo, command_noise=args.command_noise)
    if args.approach_jitter is not None:
        demo = replace(demo, approach_jitter=args.approach_jitter)
    if args.grasp_choices is not None:
        demo = replace(demo, grasp_choices=args.grasp_choices)
    if args.container_shift is not None:
        demo = replace(demo, container_shift=args.container_shift)
    if args.joint_limit_set is not None:
        sets = [s for s in demo.joint_limit_sets if s.name == args.joint_limit_set]
        if not sets:
            names = ", ".join(s.name for s in demo.joint_limit_sets)
            raise HmlfdError(f"--joint-limit-set {args.joint_limit_set!r}: the scenario has {names}")
        demo = replace(demo, joint_limit_sets=sets)
    scenario = replace(scenario, demonstrator=demo)
    check_scenario(scenario, f"{args.scenario} with the teacher's flags")
    return scenario


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    scenario = teacher_scenario(scenario_from_args(args), args)
    scenario_yaml = scenario_to_yaml(scenario)
    check_writable(args.out)
    if args.html:
        check_writable(args.html, "--html")
    first_seed, needed = args.seed, args.num_demos
    max_attempts = args.max_attempts or 2 * args.num_demos + 5
    if args.out.exists():
        if args.append:
            info = read_dataset_info(args.out)
            if info["scenario"] != scenario_yaml:
                raise HmlfdError(f"--append: {args.out} was recorded with another scenario")
            kept = [seed for seed in info["seeds"] if args.seed <= seed < args.seed + max_attempts]
            if kept:
                first_seed, needed = max(kept) + 1, max(0, args.num_demos - len(kept))
                print(f"--append: {args.out} has {len(kept)} of these {args.num_demos} demonstrations; "
                      f"{needed} to go, from seed {first_seed}", flush=True)
        elif not args.overwrite:
            raise HmlfdError(f"--out {args.out} already exists; pass --append to add to it or --overwrite to replace it")
    elif args.append:
        raise HmlfdError(f"--append: {args.out} does not exist")
    max_attempts -= first_seed - args.seed

    if args.meshcat and args.workers > 1:
        raise HmlfdError("--meshcat shows one simulation at a time; use it with --workers 1")
    meshcat = meshcat_from_args(args, needed=args.meshcat or args.html)
    if meshcat is not None and args.meshcat:
        print(f"MeshCat: {meshcat.web_url()}", flush=True)
    # MeshCat costs about a third of the wall time, so only the episodes that are watched or
    # saved as HTML run on a diagram with it. Results are identical either way.
    rd_viewed = build_record_diagram(scenario, meshcat) if meshcat is not None else None

    start = time.perf_counter()
    attempted, succeeded, failures = 0, 0, []
    step_passes = np.zeros(scenario.task.num_steps, dtype=int)
    replace_existing = args.overwrite
    html_saved = None
    bar = tqdm(total=needed, desc="demonstrations", unit="demo", dynamic_ncols=True)
    if args.workers > 1:
        attempts = _pooled_attempts(scenario, first_seed, max_attempts, needed, args.workers)
    else:
        attempts = _sequential_attempts(scenario, first_seed, max_attempts, needed, rd_viewed,
                                        watch=args.meshcat, record_html=bool(args.html))
    try:
        for seed, result in attempts:
            attempted += 1
            step_passes += result.step_success == 1
            if not result.success:
                failures.append({"seed": seed, "message": result.message, "step_success": result.step_success.tolist()})
                tqdm.write(f"attempt {attempted} (seed {seed}) failed: {result.message}; retrying with seed {seed + 1}")
                continue
            # --overwrite: the old file is replaced, in one rename, only once a new episode is ready
            append_episode(args.out, scenario_yaml, scenario.recorder.rate_hz, result, start_new=replace_existing,
                           task=scenario.task)
            replace_existing = False
            succeeded += 1
            if args.html and not html_saved:
                if not result.recorded_meshcat:  # ran in a worker: replay it here, it is deterministic
                    run_episode(rd_viewed, result.spec, record_meshcat=True)
                write_text_atomically(args.html, meshcat.StaticHtml())
                html_saved = str(args.html)
            bar.update(1)
            bar.set_postfix(seed=seed, samples=int(result.data["time"].shape[0]), sim_s=round(result.sim_time, 1), wall_s=round(result.wall_time, 1))
    finally:
        attempts.close()
        bar.close()
    wall = time.perf_counter() - start

    print(f"{succeeded} of {needed} demonstrations recorded in {attempted} attempts "
          f"({len(failures)} failed) in {wall:.0f} s -> {args.out}")
    for f in failures:
        print(f"  seed {f['seed']}: {f['message']}")
    if html_saved:
        print(f"MeshCat playback: {html_saved}")
    if succeeded < needed:
        print(f"gave up after {attempted} attempts (--max-attempts {max_attempts})")
    if args.json:
        print_json({
            "attempted": attempted,
            "succeeded": succeeded,
            "failed": failures,
            "task": scenario.task.name,
            "step_success": {name: int(n) for name, n in zip(scenario.task.step_names(), step_passes)},
            "wall_s": round(wall, 2),
            "out": str(args.out),
            "html": html_saved,
        })
    return 0 if succeeded == needed else 1


def _sequential_attempts(scenario, first_seed, max_attempts, needed, rd_viewed, watch, record_html):
    """Runs attempts one after the other in this process; yields (seed, result)."""
    rd_plain = None
    successes = 0
    for seed in range(first_seed, first_seed + max_attempts):
        if successes >= needed:
            return
        viewed = rd_viewed is not None and (watch or (record_html and successes == 0))
        if not viewed:
            rd_plain = rd_plain or build_record_diagram(scenario)
        result = run_episode(rd_viewed if viewed else rd_plain, sample_episode(scenario, seed),
                             record_meshcat=viewed and record_html and successes == 0)
        successes += result.success
        yield seed, result


_WORKER_DIAGRAM = None


def _init_worker(scenario_yaml: str) -> None:
    global _WORKER_DIAGRAM
    _WORKER_DIAGRAM = build_record_diagram(scenario_from_yaml(scenario_yaml))


def _worker_episode(seed: int):
    return run_episode(_WORKER_DIAGRAM, sample_episode(_WORKER_DIAGRAM.scenario, seed))


def _pooled_attempts(scenario, first_seed, max_attempts, needed, workers):
    """Runs attempts in `workers` processes; yields (seed, result) in seed order, starting a
    seed only if the successes so far plus the attempts under way could still fall short."""
    with worker_pool(workers, _init_worker, (scenario_to_yaml(scenario),)) as pool:
        pending, next_seed, successes = {}, first_seed, 0
        while True:
            while (len(pending) < workers and next_seed < first_seed + max_attempts
                   and successes + len(pending) < needed):
                pending[next_seed] = pool.apply_async(_worker_episode, (next_seed,))
                next_seed += 1
            if not pending:
                return
            seed = min(pending)
            result = pending.pop(seed).get()
            successes += result.success
            yield seed, result


def cli() -> None:
    run(main)
