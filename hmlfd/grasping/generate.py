"""generate_piles: random piles of one object kind with their GPN labels, into HDF5.

Pile i uses seed S + i, so the same seed gives the same piles, with any number of workers.
"""

import time
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed
from tqdm import tqdm

from hmlfd import DIAGRAMS_DIR
from hmlfd.cli import ArgumentParser, non_negative_int, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import check_writable
from hmlfd.grasping.figures import plot_pile_labels
from hmlfd.grasping.labels import GRID, OFFSETS, YAW_BINS, PileLabels, label_pile
from hmlfd.grasping.pile_dataset import append_piles, read_pile_file
from hmlfd.grasping.piles import build_pile_diagram, generate_pile, load_pile_scenario
from hmlfd.parallel import add_fanout_arguments, worker_pool

DEFAULT_PILE_SCENARIO = DIAGRAMS_DIR / "piles.yaml"


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="generate_piles.py",
        description="Generate random piles of cups or nuts in the bin (Algorithm 2), image them with the "
        "overhead depth and label cameras, and label the collision-free grasp points for the two-stage GPN.",
        epilog="Pile i uses seed S + i. Each pile (or batch of --flush-every) is written atomically as it "
        "finishes, so a stopped run keeps what it finished and --append goes on with it. "
        "Example: generate_piles.py --object nut --num-piles 200 --seed 0 --out nut_piles.h5 --workers 2",
    )
    p.add_argument("--object", required=True, help="object kind, e.g. cup or nut (see diagrams/piles.yaml)")
    p.add_argument("--num-piles", type=positive_int, required=True)
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the first pile (default 0)")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    p.add_argument("--scenario", type=Path, default=DEFAULT_PILE_SCENARIO, help="pile scenario YAML")
    add_fanout_arguments(p)
    p.add_argument("--flush-every", type=positive_int, default=1,
                   help="piles per atomic write (default 1: a killed run loses no finished pile; more writes "
                   "less often, for files of thousands of piles)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    mode.add_argument("--append", action="store_true",
                      help="go on with an existing --out of the same scenario and object: its piles of seeds "
                      "S..S+N-1 are kept, the others generated (the same command again finishes a stopped run)")
    p.add_argument("--figure", type=Path, help="draw the first pile's labels (thesis fig. 4.2) to this PNG")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def pile_record(pd, seed: int) -> dict:
    pile = generate_pile(pd, seed)
    camera = next(iter(pile.cameras.values()))
    geometry, ok, labels = label_pile(pile.poses, pile.free, pile.images["depth"], camera["X_WC"], camera["K"],
                                      pd.grasp_points.pairs(), pd.bin_pose, pd.scenario.bin_inner_half_size,
                                      pd.scenario.fingers)
    return {
        "seed": seed, "settle_time": pile.settle_time, "settled": pile.settled,
        "depth": pile.images["depth"], "label": pile.images["label"], "poses": pile.poses,
        "in_bin": pile.in_bin, "free": pile.free, "usable": ok, "grid": labels.grid, "cells": labels.cells,
        "classes": labels.classes, "grasp_of_cell": labels.grasp_of_cell,
        "_tips": geometry.tips, "_camera": camera,
    }


_WORKER = None


def _init_worker(scenario_path: str, object_name: str) -> None:
    global _WORKER
    _WORKER = build_pile_diagram(load_pile_scenario(scenario_path), object_name)


def _worker_pile(seed: int) -> dict:
    return pile_record(_WORKER, seed)


def pile_records(scenario_path, object_name, seeds, workers, pd):
    """The pile records of `seeds`, in seed order: in this process (`pd`) with one worker, else
    from `workers` Ray actors that each load `scenario_path`."""
    if workers == 1:
        for seed in seeds:
            yield pile_record(pd, seed)
        return
    with worker_pool(workers, _init_worker, (str(scenario_path), object_name)) as pool:
        yield from pool.imap(_worker_pile, seeds)  # in seed order


def pile_header(pd, record) -> dict:
    """The file attributes of a pile dataset: what the GPN and its proposals need to map
    between grid cells, pixels and the world (camera, bin, floor), from the first pile."""
    camera = record["_camera"]
    scenario = pd.scenario
    return {
        "scenario": yaml_dump_typed(scenario), "object": pd.object_name, "grid": GRID, "offsets": OFFSETS,
        "yaw_bins": YAW_BINS, "bin_pose": pd.bin_pose.GetAsMatrix4(),
        "bin_inner_half_size": np.asarray(scenario.bin_inner_half_size), "camera": scenario.cameras[0].config.name,
        "camera_X_WC": camera["X_WC"], "camera_K": camera["K"],
        "floor_distance": float(camera["X_WC"][2, 3] - pd.bin_pose.translation()[2] - scenario.bin_floor_height),
        "grasp_pairs": pd.grasp_points.pairs(), "cube_size": pd.grasp_points.cube_size,
    }


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    scenario = load_pile_scenario(args.scenario)
    check_writable(args.out)
    if args.figure:
        check_writable(args.figure, "--figure")
    if args.out.exists() and not (args.overwrite or args.append):
        raise HmlfdError(f"--out {args.out} already exists; pass --append to go on with it or --overwrite to replace it")
    pd = build_pile_diagram(scenario, args.object)  # also checks the object name
    header = None
    seeds = list(range(args.seed, args.seed + args.num_piles))
    if args.append and args.out.exists():
        existing = read_pile_file(args.out)
        attrs = existing["attrs"]
        if attrs["object"] != args.object or attrs["scenario"] != yaml_dump_typed(scenario):
            raise HmlfdError(f"--append: {args.out} holds {attrs['object']} piles of another scenario or object; "
                             "use another --out")
        kept = set(existing["seeds"])
        seeds = [seed for seed in seeds if seed not in kept]
        print(f"--append: {args.out} has {args.num_piles - len(seeds)} of these {args.num_piles} piles; "
              f"generating the other {len(seeds)}", flush=True)
    start = time.perf_counter()
    batch, stats = [], {"cells": [], "usable": [], "settled": [], "in_bin": [], "labelled": []}
    start_new = args.overwrite
    figure = None
    bar = tqdm(total=len(seeds), desc=f"{args.object} piles", unit="pile", dynamic_ncols=True)
    records = pile_records(args.scenario, args.object, seeds, args.workers, pd)
    try:
        for record in records:
            if args.figure and figure is None:
                labels = PileLabels(record["grid"], record["cells"], record["classes"], record["grasp_of_cell"])
                figure = plot_pile_labels(record["depth"], record["_tips"], record["free"], record["usable"], labels,
                                          record["_camera"],
                                          pd.bin_pose, scenario.bin_inner_half_size, args.figure,
                                          f"{args.object} pile, seed {record['seed']}")
            header = header or pile_header(pd, record)
            stats["cells"].append(len(record["cells"]))
            stats["usable"].append(record["usable"].mean())
            stats["settled"].append(record["settled"])
            stats["in_bin"].append(record["in_bin"].mean())
            stats["labelled"].append(int(record["in_bin"].sum()) * record["free"].shape[1])  # every kept object's grasps
            batch.append(record)
            bar.update(1)
            bar.set_postfix(seed=record["seed"], cells=len(record["cells"]), settle_s=round(record["settle_time"], 2))
            if len(batch) >= args.flush_every:
                append_piles(args.out, batch, header, start_new)
                batch, start_new = [], False
    finally:
        records.close()
        if batch:  # an interrupted run still keeps every pile it finished
            append_piles(args.out, batch, header, start_new)
        bar.close()
    wall = time.perf_counter() - start
    info = read_pile_file(args.out)
    summary = {
        "object": args.object, "num_piles": len(info["piles"]), "out": str(args.out), "wall_s": round(wall, 2),
        "generated": len(seeds), "piles_per_minute": round(60.0 * len(seeds) / wall, 2),
        "labelled_grasps": int(sum(stats["labelled"])), "grasps_per_minute": round(60.0 * sum(stats["labelled"]) / wall, 1),
        **{name: float(np.mean(stats[key])) if seeds else None for name, key in (
            ("mean_positive_cells", "cells"), ("usable_grasp_fraction", "usable"), ("settled_fraction", "settled"),
            ("in_bin_fraction", "in_bin"))},
        "figure": str(figure) if figure else None,
    }
    if seeds:
        print(f"{len(seeds)} {args.object} piles in {wall:.0f} s ({summary['piles_per_minute']} per minute) "
              f"-> {args.out} ({summary['num_piles']} in all); {summary['mean_positive_cells']:.1f} positive cells "
              f"per pile, {summary['settled_fraction']:.0%} settled")
    if args.json:
        print_json(summary)
    return 0


def cli() -> None:
    run(main)
