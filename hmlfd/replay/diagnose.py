"""diagnose_grasps: where a learned policy closes its gripper for the first grasp, against where
the cup is. For each held-out seed it runs the policy in closed loop until its gripper command
first drops below half the cup's width and reports the tcp's horizontal miss from the cup's centre,
its height above the teacher's grasp height, and how far the cup had been pushed by then. A
policy that closes at the right moment but beside the cup has a perception or generalization
problem, not a timing one.
"""

import numpy as np

from hmlfd import DEFAULT_SCENARIO
from hmlfd.cli import ArgumentParser, non_negative_int, positive_int, print_json, run
from hmlfd.replay.episode import LEARNED_MODES

CLOSING = 0.06  # m of commanded opening: below it the policy is closing on the cup
GRASP_HEIGHT = 0.06  # m: the cup's grasp points' height above its base


def first_grasp(rd, seed: int, until: float = 15.0) -> dict:
    """Runs `rd` (a replay diagram) from seed's initial state until its first close; what it missed by."""
    from pydrake.systems.analysis import Simulator

    from hmlfd.world.episodes import sample_episode, set_episode_world
    from hmlfd.world.models import task_body
    from hmlfd.world.station import set_robot_at_home, station_handles

    scenario = rd.scenario
    context = rd.diagram.CreateDefaultContext()
    set_robot_at_home(rd.station, rd.station.GetMyMutableContextFromRoot(context), scenario)
    plant = station_handles(rd.station, scenario).plant
    plant_context = plant.GetMyMutableContextFromRoot(context)
    spec = sample_episode(scenario, seed)
    set_episode_world(plant, plant_context, scenario.task, spec)
    simulator = Simulator(rd.diagram, context)
    simulator.Initialize()
    station_context = rd.station.GetMyContextFromRoot(context)
    controller_context = rd.controller.controller.GetMyContextFromRoot(context)
    first = scenario.task.steps[0].pick  # the object of the first grasp (task 2: the cup)
    cup = task_body(plant, first)
    while context.get_time() < until:
        simulator.AdvanceTo(context.get_time() + 0.1)
        if rd.controller.gripper_command.Eval(controller_context)[0] < CLOSING:
            tcp = rd.station.GetOutputPort("ee_pose").Eval(station_context)[:3]
            p_cup = plant.EvalBodyPoseInWorld(plant_context, cup).translation()
            return {"seed": seed, "time": round(context.get_time(), 1),
                    "miss_cm": round(100 * float(np.hypot(*(p_cup[:2] - tcp[:2]))), 1),
                    "height_cm": round(100 * float(tcp[2] - p_cup[2] - GRASP_HEIGHT), 1),
                    "cup_pushed_cm": round(100 * float(np.hypot(*(p_cup[:2] - np.array(spec.object_poses[scenario.task.object_names.index(first)][:2])))), 1)}
    return {"seed": seed, "time": None, "miss_cm": None, "height_cm": None, "cup_pushed_cm": None}


def main(argv=None) -> int:
    from hmlfd.learning.bundle import load_bundle
    from hmlfd.replay.episode import build_replay_diagram
    from hmlfd.world.scenario import load_scenario

    p = ArgumentParser(prog="diagnose_grasps.py", description=__doc__.split("\n\n")[0].replace("diagnose_grasps: ", ""),
                       epilog="Example: diagnose_grasps.py --policy runs/demo/privileged --mode privileged --episodes 10")
    p.add_argument("--policy", required=True, help="policy bundle folder")
    p.add_argument("--mode", default="lstm", choices=[m for m in LEARNED_MODES if m != "hierarchical"],
                   help="lstm (a vision bundle) or privileged (a privileged bundle)")
    p.add_argument("--episodes", type=positive_int, default=10)
    p.add_argument("--seconds", type=float, default=15.0, help="give up on a seed after this long (default 15)")
    p.add_argument("--seed", type=non_negative_int, default=100_000)
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    args = p.parse_args(argv)
    rd = build_replay_diagram(load_scenario(DEFAULT_SCENARIO), args.mode, load_bundle(args.policy))
    if not args.seconds > 0:
        from hmlfd.errors import HmlfdError

        raise HmlfdError(f"--seconds must be positive, got {args.seconds}")
    rows = [first_grasp(rd, args.seed + i, args.seconds) for i in range(args.episodes)]
    for r in rows:
        print(f"seed {r['seed']}: " + (f"closes at {r['time']} s, {r['miss_cm']} cm beside the cup, {r['height_cm']} cm "
                                       f"above the grasp height, cup pushed {r['cup_pushed_cm']} cm"
                                       if r["time"] is not None else "never closes"))
    misses = [r["miss_cm"] for r in rows if r["miss_cm"] is not None]
    summary = {"policy": args.policy, "mode": args.mode, "episodes": rows,
               "median_miss_cm": float(np.median(misses)) if misses else None, "closed": len(misses)}
    print(f"median miss {summary['median_miss_cm']:.1f} cm over the {len(misses)} of {len(rows)} episodes that closed"
          if misses else f"the policy closed its gripper in none of {len(rows)} episodes")
    if args.json:
        print_json(summary)
    return 0


def cli() -> None:
    run(main)
