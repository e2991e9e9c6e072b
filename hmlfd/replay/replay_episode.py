"""replay: one closed-loop episode of task 2 from a seed's initial state, watched live in
MeshCat or saved as a static HTML replay."""

from pathlib import Path

import numpy as np

from hmlfd.cli import ArgumentParser, non_negative_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable, write_text_atomically
from hmlfd.replay.episode import HIERARCHY_MODES, MODES, build_replay_diagram, run_replay_episode
from hmlfd.viewer import add_meshcat_arguments, meshcat_from_args
from hmlfd.world.scenario import add_scenario_arguments, scenario_from_args


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="replay.py",
        description="Run one episode of a task (task 2 unless --task) in closed loop: the hierarchy (its task controller "
        "learned from the demonstrations, grasp and place skills; --skills) or the LSTM alone (--policy) drives the UR10.",
        epilog="Example: replay.py --skills runs/demo/skills --seed 100000 --html replay.html",
    )
    p.add_argument("--policy", type=Path, help="policy bundle folder (train_policy.py --out), for lstm and privileged")
    p.add_argument("--skills", type=Path, help="skill library (grasp skills, and places.json from learn_places.py); with it the default mode is hierarchical")
    p.add_argument("--seed", type=non_negative_int, default=100_000, help="initial state's seed (default 100000)")
    p.add_argument("--mode", choices=MODES, help="default: hierarchical with --skills, else lstm")
    add_scenario_arguments(p)
    p.add_argument("--seconds", type=float, help="simulate at most this long (default: the scenario's max_episode_time)")
    p.add_argument("--html", type=Path, help="save the episode as a MeshCat HTML replay (open it in any browser)")
    add_meshcat_arguments(p, live="the episode")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    mode = args.mode or ("hierarchical" if args.skills else "lstm")
    if args.seconds is not None and not args.seconds > 0:
        raise HmlfdError(f"--seconds must be positive, got {args.seconds}")
    scenario = scenario_from_args(args)
    step_names = scenario.task.step_names()
    if args.html:
        check_writable(args.html, "--html")
    bundle = None
    if mode not in ("scripted", *HIERARCHY_MODES):
        if args.policy is None:
            raise HmlfdError(f"mode {mode} needs --policy")
        from hmlfd.learning.bundle import load_bundle

        bundle = load_bundle(args.policy)
    meshcat = meshcat_from_args(args, needed=args.meshcat or args.html)
    if args.meshcat:
        print(f"MeshCat: {meshcat.web_url()}", flush=True)
    rd = build_replay_diagram(scenario, mode, bundle, args.skills, meshcat)
    result = run_replay_episode(rd, args.seed, until=args.seconds, record_meshcat=meshcat is not None)
    passed = int(np.sum(result.step_success == 1))
    print(f"{mode}, seed {args.seed}: {'success' if result.success else 'failed'}, {passed}/{len(step_names)} steps, "
          f"{result.sim_time:.1f} s simulated in {result.wall_time:.1f} s" + (f" ({result.message})" if result.message else ""))
    for i, name in enumerate(step_names):
        print(f"  {i + 1} {name:<20} {'passed' if result.step_success[i] == 1 else 'not passed'}")
    for t, message in result.events:
        print(f"  {t:6.1f} s  {message}")
    if args.html:
        write_text_atomically(args.html, meshcat.StaticHtml())
        print(f"MeshCat replay: {args.html}")
    if args.meshcat:
        input("Press Enter to close MeshCat ...")
    if args.json:
        print_json({"mode": mode, "seed": args.seed, "success": result.success, "step_success": result.step_success.tolist(),
                    "sim_time": result.sim_time, "wall_time": result.wall_time, "message": result.message,
                    "events": [[t, m] for t, m in result.events], "html": str(args.html) if args.html else None})
    return 0


def cli() -> None:
    run(main)
