"""relabel_piles: recompute the GPN labels of existing pile files under the current label rules.

The labels follow from what each pile record holds (object poses, the fingertip-cube flags, the
overhead depth image), so a change to the rules in labels.py, or to the fingers in the pile
scenario, needs no new simulation. Each file is rewritten in one atomic replace.
"""

import time
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from tqdm import tqdm

from hmlfd.cli import ArgumentParser, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import updated_hdf5
from hmlfd.grasping.generate import DEFAULT_PILE_SCENARIO
from hmlfd.grasping.labels import label_pile
from hmlfd.grasping.pile_dataset import LABEL_VERSION, load_pile, read_pile_file
from hmlfd.grasping.piles import load_pile_scenario
from hmlfd.world.models import load_grasp_points

RELABELLED_KEYS = ("usable", "grid", "cells", "classes", "grasp_of_cell")


def make_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="relabel_piles.py",
        description="Recompute the usable grasps and the stage-1/stage-2 labels of pile files from generate_piles.py "
        f"under the current label rules (version {LABEL_VERSION}: fingertip cubes free, fingertip axis near "
        "horizontal, the open fingers' way down clear in the depth image), without simulating again.",
        epilog="Example: relabel_piles.py --data nut_piles.h5. The fingers come from the pile scenario's `fingers:`.",
    )
    p.add_argument("--data", type=Path, action="append", required=True, help="pile dataset to relabel (repeatable)")
    p.add_argument("--scenario", type=Path, default=DEFAULT_PILE_SCENARIO, help="pile scenario YAML (its fingers)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    return p


def relabel_file(path: Path, fingers) -> dict:
    """Relabels every pile of one file in place (atomically); returns before/after figures."""
    info = read_pile_file(path, any_labels=True)
    attrs = info["attrs"]
    pairs = load_grasp_points(str(attrs["object"])).pairs()
    if np.asarray(attrs["grasp_pairs"]).shape != pairs.shape or not np.allclose(attrs["grasp_pairs"], pairs):
        raise HmlfdError(f"{path}: the {attrs['object']} grasp points changed since these piles were generated, so "
                         "their fingertip-cube flags are stale; generate the piles again")
    X_WBin = RigidTransform(np.asarray(attrs["bin_pose"]))
    before, after, records = [], [], {}
    for name in tqdm(info["piles"], desc=f"relabel {path.name}", unit="pile", dynamic_ncols=True):
        pile = load_pile(path, name)
        _, ok, labels = label_pile(pile["poses"], pile["free"], pile["depth"], attrs["camera_X_WC"],
                                   attrs["camera_K"], pairs, X_WBin, attrs["bin_inner_half_size"], fingers)
        before.append((pile["usable"].sum(), len(pile["cells"])))
        after.append((ok.sum(), len(labels.cells)))
        records[name] = {"usable": ok, "grid": labels.grid, "cells": labels.cells, "classes": labels.classes,
                         "grasp_of_cell": labels.grasp_of_cell}
    with updated_hdf5(path) as (f, _):
        for name, record in records.items():
            group = f["piles"][name]
            for key in RELABELLED_KEYS:
                del group[key]
                group.create_dataset(key, data=np.asarray(record[key]))
        f.attrs["label_version"] = LABEL_VERSION
    before, after = np.array(before, dtype=float).reshape(-1, 2), np.array(after, dtype=float).reshape(-1, 2)
    return {"file": str(path), "num_piles": len(records),
            "usable_grasps_per_pile": {"before": float(before[:, 0].mean()), "after": float(after[:, 0].mean())},
            "positive_cells_per_pile": {"before": float(before[:, 1].mean()), "after": float(after[:, 1].mean())},
            "piles_without_label": int((after[:, 1] == 0).sum())}


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    fingers = load_pile_scenario(args.scenario).fingers
    for path in args.data:
        read_pile_file(path, any_labels=True)  # every file is checked before any is rewritten
    start = time.perf_counter()
    files = [relabel_file(path, fingers) for path in args.data]
    for s in files:
        print(f"{s['file']}: {s['num_piles']} piles; usable grasps per pile {s['usable_grasps_per_pile']['before']:.1f}"
              f" -> {s['usable_grasps_per_pile']['after']:.1f}, positive cells {s['positive_cells_per_pile']['before']:.1f}"
              f" -> {s['positive_cells_per_pile']['after']:.1f}, {s['piles_without_label']} piles without a label")
    if args.json:
        print_json({"label_version": LABEL_VERSION, "files": files, "wall_s": round(time.perf_counter() - start, 2)})
    return 0


def cli() -> None:
    run(main)
