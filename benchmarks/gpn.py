#!/usr/bin/env python3
"""GPN speed on this machine: milliseconds per depth image for stage 1 + stage 2 (coarse to
fine, up to 8 cells refined), per preset, and piles generated per minute (one process). The
GPN weights are random unless --skill names a trained skill folder; speed does not depend on
them, only on the preset."""

import argparse
import json
import time

import torch
from pydrake.math import RigidTransform

from hmlfd import DIAGRAMS_DIR
from hmlfd.grasping.generate import pile_header, pile_record
from hmlfd.grasping.gpn import PRESETS, Stage1Net, Stage2Net, load_gpn
from hmlfd.grasping.piles import build_pile_diagram, load_pile_scenario
from hmlfd.grasping.proposal import GraspProposal
from hmlfd.grasping.train import skill_header


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--object", default="nut")
    p.add_argument("--piles", type=int, default=3)
    p.add_argument("--images", type=int, default=50)
    p.add_argument("--skill", help="trained skill folder (its preset and weights)")
    p.add_argument("--quick", action="store_true", help="a small size: one pile, 5 images (a test runs it)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.piles, args.images = 1, 5
    torch.set_num_threads(2)
    scenario = load_pile_scenario(DIAGRAMS_DIR / "piles.yaml")
    pd = build_pile_diagram(scenario, args.object)
    t0 = time.perf_counter()
    records = [pile_record(pd, 5000 + k) for k in range(args.piles)]
    piles_per_minute = 60.0 * args.piles / (time.perf_counter() - t0)
    cam = records[0]["_camera"]
    attrs = pile_header(pd, records[0])
    results = {}
    presets = {"skill": load_gpn(args.skill)[:3]} if args.skill else {n: (c, Stage1Net(c), Stage2Net(c)) for n, c in PRESETS.items()}
    for name, (cfg, s1, s2) in presets.items():
        cfg = type(cfg)(**{**cfg.__dict__, "threshold": 0.0})  # always refine the best cell: no early way out
        meta = load_gpn(args.skill)[3] if args.skill else {"object": args.object, **skill_header(attrs, cfg)}
        gpn = GraspProposal(cfg, s1.eval(), s2.eval(), meta)
        X_WC = RigidTransform(cam["X_WC"])
        gpn.propose(records[0]["depth"], X_WC)  # warm-up
        t0 = time.perf_counter()
        for k in range(args.images):
            gpn.propose(records[k % len(records)]["depth"], X_WC)
        results[name] = 1e3 * (time.perf_counter() - t0) / args.images
    for name, ms in results.items():
        print(f"GPN {name:8s} stage 1 + stage 2: {ms:7.2f} ms per depth image")
    print(f"{args.object} piles generated per minute (one process): {piles_per_minute:.2f}")
    if args.json:
        print(json.dumps({"ms_per_image": results.get("default", results.get("skill")),
                          "ms_per_image_by_preset": results, "piles_per_minute": piles_per_minute}, sort_keys=True))


if __name__ == "__main__":
    main()
