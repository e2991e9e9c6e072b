#!/usr/bin/env python3
"""Pile generation throughput (generate_piles.py's own path: settle, image, label), the
scenario as given against the old settling path in the same run, with 1 and 2 workers.

The old path is the same scenario with `pile.fall_time: 0` (hydroelastic from the drop on),
`pile.settle_measure: generalized` and `settle_speed: 0.03` (still = every velocity coordinate
under 0.03 m/s or rad/s), as piles were made before. Both paths' piles are described beside
their speed, so that a faster path that changed what a pile is shows here: objects kept in the
bin, settled fraction, usable grasps and positive cells per pile, how high the pile stands, how
many objects rest on others and how many lean.

Example: benchmarks/piles.py --object nut --piles 6 --workers 1 2 --json
"""

import argparse
import copy
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from hmlfd.grasping.generate import DEFAULT_PILE_SCENARIO, pile_records
from hmlfd.grasping.piles import build_pile_diagram, load_pile_scenario, pile_shape, settle_pile, settled_drift

QUICK_COUNT = 4  # objects per pile with --quick
OLD_PATH = {"fall_time": 0.0, "settle_measure": "generalized", "settle_speed": 0.03}  # piles before 2026-12-18


def measure(scenario, path: Path, object_name: str, seeds: list, workers: int) -> dict:
    pd = build_pile_diagram(scenario, object_name)
    start = time.perf_counter()
    records = list(pile_records(path, object_name, seeds, workers, pd))
    wall = time.perf_counter() - start
    labelled = sum(int(r["in_bin"].sum()) * r["free"].shape[1] for r in records)  # every grasp of every kept object
    usable = sum(int(r["usable"].sum()) for r in records)
    heights = np.concatenate([r["poses"][r["in_bin"], 2] for r in records])
    stacked, tilted = zip(*(pile_shape(pd, r["poses"][r["in_bin"]]) for r in records))
    return {
        "workers": workers, "piles": len(records), "wall_s": round(wall, 2),
        "piles_per_minute": round(60.0 * len(records) / wall, 3),
        "grasps_per_minute": round(60.0 * labelled / wall, 1),
        "usable_grasps_per_minute": round(60.0 * usable / wall, 1),
        "mean_settle_time_s": round(float(np.mean([r["settle_time"] for r in records])), 3),
        "settled_fraction": float(np.mean([r["settled"] for r in records])),
        "in_bin_fraction": round(float(np.mean([r["in_bin"].mean() for r in records])), 3),
        "usable_grasps_per_pile": round(usable / len(records), 2),
        "positive_cells_per_pile": round(float(np.mean([len(r["cells"]) for r in records])), 2),
        "object_height_m": {"mean": round(float(heights.mean()), 4), "max": round(float(heights.max()), 4)},
        "stacked_fraction": round(float(np.mean(stacked)), 3), "tilted_fraction": round(float(np.mean(tilted)), 3),
    }


def drift(scenario, object_name: str, seeds: list) -> dict:
    """mm the piles called settled still move in the next second (settled_drift), over `seeds`."""
    pd = build_pile_diagram(scenario, object_name)
    values = [1000.0 * settled_drift(pd, settle_pile(pd, seed)[0]) for seed in seeds]
    return {"piles": len(values), "mean_mm": round(float(np.mean(values)), 2), "max_mm": round(float(np.max(values)), 2)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="nut", help="object kind of the piles (default nut)")
    p.add_argument("--piles", type=int, default=6, help="piles per measurement (default 6)")
    p.add_argument("--seed", type=int, default=70000, help="seed of the first pile (default 70000)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to measure (default 1 2)")
    p.add_argument("--scenario", type=Path, default=DEFAULT_PILE_SCENARIO, help="pile scenario YAML (default diagrams/piles.yaml)")
    p.add_argument("--drift", type=int, default=0, metavar="N",
                   help="also measure how far the first N piles of each path still move in the second after settling")
    p.add_argument("--quick", action="store_true", help=f"a first look: 2 piles of {QUICK_COUNT} objects, one worker")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args(argv)
    if args.piles < 1 or min(args.workers) < 1:
        p.error("--piles and --workers must be positive")
    new = load_pile_scenario(args.scenario)
    if args.object not in new.pile.counts:
        p.error(f"unknown object {args.object!r} (the scenario knows: {', '.join(sorted(new.pile.counts))})")
    if args.quick:
        args.piles, args.workers = 2, [1]
        new.pile.counts = {args.object: min(QUICK_COUNT, new.pile.counts[args.object])}
    old = copy.deepcopy(new)
    for key, value in OLD_PATH.items():
        setattr(old.pile, key, value)
    seeds = list(range(args.seed, args.seed + args.piles))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, scenario in (("baseline", old), ("scenario", new)):
            path = Path(tmp) / f"{name}.yaml"  # what each worker process loads
            path.write_text(yaml_dump_typed(scenario))
            results[name] = {str(w): measure(scenario, path, args.object, seeds, w) for w in args.workers}
            if args.drift:
                results[name]["drift"] = drift(scenario, args.object, seeds[:args.drift])
    out = {
        "scenario_file": str(args.scenario), "object": args.object, "objects_per_pile": new.pile.counts[args.object],
        "piles": args.piles,
        "seeds": [seeds[0], seeds[-1]], "fall_time": new.pile.fall_time, "settle_measure": new.pile.settle_measure,
        "piles_per_minute": {str(w): results["scenario"][str(w)]["piles_per_minute"] for w in args.workers},
        "grasps_per_minute": {str(w): results["scenario"][str(w)]["grasps_per_minute"] for w in args.workers},
        "speedup": {str(w): round(results["scenario"][str(w)]["piles_per_minute"]
                                  / results["baseline"][str(w)]["piles_per_minute"], 2) for w in args.workers},
        "scenario": results["scenario"], "baseline": results["baseline"],
    }
    print(f"{args.piles} {args.object} piles of {out['objects_per_pile']} (seeds {seeds[0]}-{seeds[-1]}):")
    for w in map(str, args.workers):
        b, s = results["baseline"][w], results["scenario"][w]
        print(f"  {w} worker(s): {s['piles_per_minute']:.2f} piles/min, {s['grasps_per_minute']:.0f} grasps/min "
              f"(old path {b['piles_per_minute']:.2f}, {b['grasps_per_minute']:.0f}: x{out['speedup'][w]:.2f}); "
              f"settle {s['mean_settle_time_s']:.2f} s simulated (old {b['mean_settle_time_s']:.2f})")
        for key in ("in_bin_fraction", "settled_fraction", "usable_grasps_per_pile", "positive_cells_per_pile",
                    "stacked_fraction", "tilted_fraction"):
            print(f"      {key}: {s[key]} (old {b[key]})")
    if args.drift:
        b, s = results["baseline"]["drift"], results["scenario"]["drift"]
        print(f"  moved in the second after settling ({s['piles']} piles): mean {s['mean_mm']} mm, max {s['max_mm']} mm "
              f"(old path {b['mean_mm']}, {b['max_mm']} mm)")
    if args.json:
        print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
