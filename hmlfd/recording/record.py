"""record_demonstrations: ask for N successful demonstrations of task 2 and store them.

Attempt k uses seed S + k. A failed attempt (an IK target out of reach, a step predicate that
does not hold, a timeout) is reported and the next seed is tried, up to --max-attempts
(default 2N + 5) attempts in all.
"""

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hmlfd import DEFAULT_SCENARIO
from hmlfd.cli import ArgumentParser, non_negative_int, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.recording.dataset import append_episode, check_writable, read_dataset_info
from hmlfd.recording.demonstrator import sample_episode
from hmlfd.recording.episode import build_record_diagram, run_episode
from hmlfd.world.predicates import NUM_STEPS, STEP_NAMES
from hmlfd.world.scenario import load_scenario, scenario_to_yaml


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="record_demonstrations.py",
        description="Record scripted demonstrations of task 2 (pick the cup, place it in the box, "
        "pick the nut, drop it in the cup, pick the cup with the nut, place it on the table) "
        "into an HDF5 dataset laid out like robomimic.",
    )
    p.add_argument("--num-demos", type=positive_int, required=True, help="successful demonstrations wanted")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the first attempt (default 0)")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    p.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario YAML (default diagrams/task2.yaml)")
    p.add_argument("--max-attempts", type=positive_int, help="give up after this many attempts (default 2N + 5)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--append", action="store_true", help="add to an existing dataset of the same scenario")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing file (at the first finished episode)")
    p.add_argument("--html", type=Path, help="save the MeshCat playback of the first demonstration as static HTML")
    p.add_argument("--meshcat", action="store_true", help="show the demonstrations live in MeshCat")
    p.add_argument("--meshcat-port", type=positive_int, help="MeshCat port (default: the first free one from 7000)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def start_meshcat(port=None):
    from pydrake.geometry import Meshcat

    try:
        meshcat = Meshcat(port) if port else Meshcat()
    except RuntimeError as e:
        where = f"port {port}" if port else "any port from 7000"
        raise HmlfdError(f"MeshCat could not listen on {where} (in use?): {' '.join(str(e).split())}") from None
    meshcat.SetCameraPose([1.9, 1.3, 1.1], [0.5, -0.1, 0.1])  # looking at the work area
    return meshcat


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    scenario = load_scenario(args.scenario)
    scenario_yaml = scenario_to_yaml(scenario)
    check_writable(args.out)
    if args.html:
        check_writable(args.html, "--html")
    if args.out.exists():
        if args.append:
            info = read_dataset_info(args.out)
            if info["scenario"] != scenario_yaml:
                raise HmlfdError(f"--append: {args.out} was recorded with another scenario")
        elif not args.overwrite:
            raise HmlfdError(f"--out {args.out} already exists; pass --append to add to it or --overwrite to replace it")
    elif args.append:
        raise HmlfdError(f"--append: {args.out} does not exist")
    max_attempts = args.max_attempts or 2 * args.num_demos + 5

    meshcat = start_meshcat(args.meshcat_port) if (args.meshcat or args.html) else None
    if meshcat is not None and args.meshcat:
        print(f"MeshCat: {meshcat.web_url()}", flush=True)
    # MeshCat costs about a third of the wall time: once the HTML is saved (and unless the user
    # watches live), the remaining episodes run on a diagram without it. Results are identical.
    rd_viewed = build_record_diagram(scenario, meshcat) if meshcat is not None else None
    rd_plain = None

    start = time.perf_counter()
    attempted, succeeded, failures = 0, 0, []
    step_passes = np.zeros(NUM_STEPS, dtype=int)
    replace_existing = args.overwrite
    html_saved = None
    bar = tqdm(total=args.num_demos, desc="demonstrations", unit="demo", dynamic_ncols=True)
    try:
        while succeeded < args.num_demos and attempted < max_attempts:
            seed = args.seed + attempted
            attempted += 1
            if args.meshcat or (args.html and not html_saved):
                rd = rd_viewed
            else:
                rd = rd_plain = rd_plain or build_record_diagram(scenario)
            result = run_episode(rd, sample_episode(scenario, seed), record_meshcat=bool(args.html and not html_saved))
            step_passes += result.step_success == 1
            if not result.success:
                failures.append({"seed": seed, "message": result.message, "step_success": result.step_success.tolist()})
                tqdm.write(f"attempt {attempted} (seed {seed}) failed: {result.message}; retrying with seed {seed + 1}")
                continue
            if replace_existing and args.out.exists():
                args.out.unlink()  # --overwrite: the old file goes only once a new episode is ready
            replace_existing = False
            append_episode(args.out, scenario_yaml, scenario.recorder.rate_hz, result)
            succeeded += 1
            if args.html and not html_saved:
                write_text_atomically(args.html, meshcat.StaticHtml())
                html_saved = str(args.html)
            bar.update(1)
            bar.set_postfix(seed=seed, samples=int(result.data["time"].shape[0]), sim_s=round(result.sim_time, 1), wall_s=round(result.wall_time, 1))
    finally:
        bar.close()
    wall = time.perf_counter() - start

    print(f"{succeeded} of {args.num_demos} demonstrations recorded in {attempted} attempts "
          f"({len(failures)} failed) in {wall:.0f} s -> {args.out}")
    for f in failures:
        print(f"  seed {f['seed']}: {f['message']}")
    if html_saved:
        print(f"MeshCat playback: {html_saved}")
    if args.json:
        print_json({
            "attempted": attempted,
            "succeeded": succeeded,
            "failed": failures,
            "step_success": {name: int(n) for name, n in zip(STEP_NAMES, step_passes)},
            "wall_s": round(wall, 2),
            "out": str(args.out),
            "html": html_saved,
        })
    if succeeded < args.num_demos:
        print(f"gave up after {attempted} attempts (--max-attempts)")
        return 1
    return 0


def cli() -> None:
    run(main)
