"""demonstration_curve: how many demonstrations the hierarchy needs. For each count N, the task is
learned from the first N successful demonstrations of a file (learning/places.py, into a skill
library of its own beside the same grasp skills), and the hierarchy (and, with --modes, its
stand-in) runs the same held-out seeds in closed loop. Writes a JSON (rewritten after each count,
so a stopped run keeps the counts it finished) and a figure of full-task success against N.
"""

import json
import time
from pathlib import Path

from hmlfd.cli import ArgumentParser, non_negative_int, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable, write_text_atomically
from hmlfd.learning.places import learn_places
from hmlfd.parallel import add_fanout_arguments
from hmlfd.world.scenario import add_scenario_arguments, scenario_from_args


def make_parser() -> ArgumentParser:
    p = ArgumentParser(prog="demonstration_curve.py",
                       description="Learn the task from the first N demonstrations for each N, and run the hierarchy "
                       "on the same held-out seeds: full-task success against the number of demonstrations.",
                       epilog="Example: demonstration_curve.py --data demos_nut_first.h5 --skills runs/demo/skills "
                       "--task diagrams/tasks/nut_first.yaml --demos 1,2,5,10,20 --episodes 10 --out curve.json "
                       "--figure curve.png --workers 2")
    p.add_argument("--data", type=Path, required=True, help="demonstrations of the task (record_demonstrations.py)")
    p.add_argument("--skills", type=Path, required=True, help="skill library whose grasp skills the hierarchy uses")
    p.add_argument("--demos", default="1,2,5,10,20", help="comma-separated demonstration counts (default 1,2,5,10,20)")
    p.add_argument("--modes", default="hierarchical", help="hierarchical and/or fixed_order (default hierarchical)")
    p.add_argument("--episodes", type=positive_int, default=10, help="held-out episodes per count and mode (default 10)")
    p.add_argument("--seed", type=non_negative_int, default=100_000, help="seed of the first episode (default 100000)")
    add_scenario_arguments(p)
    add_fanout_arguments(p)
    p.add_argument("--out", type=Path, required=True, help="the curve's JSON; the per-count libraries go beside it")
    p.add_argument("--figure", type=Path, help="save the curve (PNG)")
    p.add_argument("--json", action="store_true", help="print the curve as one JSON line at the end")
    return p


def parse_counts(text: str) -> list[int]:
    try:
        counts = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise HmlfdError(f"--demos: comma-separated whole numbers, not {text!r}") from None
    if not counts or counts[0] < 1:
        raise HmlfdError(f"--demos: counts of at least 1, not {text!r}")
    return counts


def library_with_places(grasp_skills: Path, folder: Path, places) -> Path:
    """A skill library at `folder`: links to the grasp skills of `grasp_skills`, and `places`."""
    folder.mkdir(parents=True, exist_ok=True)
    for skill in Path(grasp_skills).iterdir():
        link = folder / skill.name
        if skill.is_dir() and not link.exists():
            link.symlink_to(skill.resolve(), target_is_directory=True)
    places.save(folder)
    return folder


def main(argv=None) -> int:
    from hmlfd.replay.evaluate import episode_record, evaluate_episodes, summarize

    args = make_parser().parse_args(argv)
    counts = parse_counts(args.demos)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in ("hierarchical", "fixed_order") for m in modes):
        raise HmlfdError(f"--modes: hierarchical and/or fixed_order, not {args.modes!r}")
    check_writable(args.out, "--out")
    if args.figure:
        check_writable(args.figure, "--figure")
    scenario = scenario_from_args(args)
    if not Path(args.skills).is_dir():
        raise HmlfdError(f"--skills {args.skills}: no such skill library")
    curve = {"data": str(args.data), "task": scenario.task.name, "modes": modes, "seed": args.seed,
             "episodes": args.episodes, "counts": []}
    start = time.perf_counter()
    for n in counts:
        places = learn_places([args.data], n)
        if places.demos < n:
            print(f"{args.data} holds {places.demos} successful demonstrations: the curve stops before {n}")
            break
        library = library_with_places(args.skills, args.out.parent / f"{args.out.stem}_libraries" / f"demos_{n}", places)
        results, interrupted = evaluate_episodes(scenario, modes, args.seed, args.episodes, args.workers,
                                                 skills=library)
        summary = summarize([episode_record(r) for r in results], modes, scenario.task.num_steps)
        curve["counts"].append({"demos": n, "sequence": [p.object for p in places.places],
                                "frames": [p.frame for p in places.places],
                                **{m: {k: summary[m][k] for k in ("n", "success_rate", "step_success",
                                                                  "mean_success_sim_time")} for m in modes}})
        curve["wall_time"] = round(time.perf_counter() - start, 1)
        write_text_atomically(args.out, json.dumps(curve, indent=1) + "\n")
        print(f"{n} demonstrations: " + ", ".join(f"{m} {summary[m]['success_rate'] * 100:.0f} %" for m in modes)
              + f" over {args.episodes} episodes (frames {curve['counts'][-1]['frames']})", flush=True)
        if interrupted:
            break
    if args.figure and curve["counts"]:
        save_curve_figure(curve, args.figure)
        print(f"figure: {args.figure}")
    if args.json:
        print_json(curve)
    return 0


def save_curve_figure(curve: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    demos = [c["demos"] for c in curve["counts"]]
    for mode in curve["modes"]:
        ax.plot(demos, [100 * c[mode]["success_rate"] for c in curve["counts"]], "o-", label=mode)
    ax.set_xscale("log")
    ax.set_xticks(demos, [str(d) for d in demos])
    ax.set_ylim(-5, 105)
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("full task (%)")
    ax.set_title(f"task {curve['task']}, {curve['episodes']} held-out episodes per point", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cli() -> None:
    run(main)
