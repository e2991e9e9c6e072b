"""train_gpn: train both GPN stages on pile datasets and write a grasp skill folder.

The folder (`--out <library>/<object>`) holds gpn.pt (weights + config, see gpn.py) and
metrics.json. Validation: every tenth pile (the last one when there are fewer than ten), never trained on.
"""

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from pydrake.math import RigidTransform
from torch import nn

from hmlfd.cli import ArgumentParser, positive_int, print_json, run
from hmlfd.errors import HmlfdError
from hmlfd.files import write_text_atomically
from hmlfd.grasping.gpn import (PRESETS, Stage1Net, Stage2Net, bin_height_map, cell_map_pixels, crop,
                                floor_height_in_bin, map_shape, save_gpn)
from hmlfd.grasping.labels import (GRID, NUM_CLASSES, cell_class_targets, cell_of, decode_class, grasp_geometry,
                                   mirror_class, mirror_image_axes)
from hmlfd.grasping.pile_dataset import load_pile, read_pile_file
from hmlfd.grasping.proposal import GraspProposal
from hmlfd.training import fit

VALID_EVERY = 10
# Weight of the stage-2 height loss (L1, height-map units) beside the class loss. On the 24 nut
# validation piles the mean height error was 4.5 mm at weight 5, 3.8 at 20, 2.6 at 50 and 2.2 at
# 100, with the class metrics unchanged.
HEIGHT_WEIGHT = 100.0


# The height map's rows run along the grid's rows (the bin's x) and its columns along the grid's
# columns, centred on the bin: mirroring either image axis mirrors the bin exactly.
MAP_FLIPS = {"rows": 0, "cols": 1}
def augment_with_mirrors(part: dict, flips: dict) -> dict:
    """The training split plus its three mirror images of the bin (x, y and both): 4x the data."""
    if not flips:
        return part
    out = {key: [part[key]] for key in ("x1", "y1", "x2", "y2", "h2")}
    for flip_rows, flip_cols in ((True, False), (False, True), (True, True)):
        image_axes = mirror_image_axes(flips, flip_rows, flip_cols)
        grid_axes = [1 + k for k, on in enumerate((flip_rows, flip_cols)) if on]
        out["x1"].append(torch.flip(part["x1"], image_axes))
        out["y1"].append(torch.flip(part["y1"].reshape(-1, GRID, GRID), grid_axes).reshape(-1, GRID * GRID))
        out["x2"].append(torch.flip(part["x2"], image_axes))
        # a mirrored crop's class j is the original's class mirror_class(j) (each mirror is its own inverse)
        out["y2"].append(part["y2"][:, torch.from_numpy(mirror_class(np.arange(NUM_CLASSES), flip_rows, flip_cols))])
        out["h2"].append(part["h2"])  # heights do not mirror
    return {**part, **{key: torch.cat(values) for key, values in out.items()}}


def skill_header(attrs, cfg) -> dict:
    """What a skill's proposals need from its pile file's attributes (`attrs`, as pile_header
    writes them): the bin, the camera and the floor, how far the fingers opened for the object when
    its grasps were labelled (the skill opens as far), the mirrors it averages over and each grid
    cell's pixels in the height map of `cfg`."""
    header = {key: np.asarray(attrs[key]).tolist() for key in
              ("bin_pose", "bin_inner_half_size", "camera_K", "floor_distance", "camera_X_WC")}
    return {**header, "opening": pile_opening(attrs), "mirror_flips": dict(MAP_FLIPS),
            "cell_pixels": cell_map_pixels(np.asarray(attrs["bin_inner_half_size"], dtype=float), cfg)}


def pile_opening(attrs) -> float:
    """m: the opening the fingers of a pile file's scenario take for its object's grasp pairs."""
    from pydrake.common.yaml import yaml_load_typed

    from hmlfd.grasping.piles import PileScenario

    try:
        fingers = yaml_load_typed(schema=PileScenario, data=str(attrs["scenario"])).fingers
    except Exception as e:  # Drake's yaml errors are RuntimeErrors of several lines
        raise HmlfdError(f"the pile file's scenario does not load ({' '.join(str(e).split())[:200]})") from None
    return fingers.opening(np.asarray(attrs["grasp_pairs"], dtype=float))


def load_training_data(paths, cfg, max_piles: int | None = None):
    """Stage-1 and stage-2 arrays from pile files (their first `max_piles` piles, in file order,
    when given), split into train and validation piles."""
    split = {"train": {"x1": [], "y1": [], "x2": [], "y2": [], "h2": [], "truth": [], "piles": []},
             "valid": {"x1": [], "y1": [], "x2": [], "y2": [], "h2": [], "truth": [], "piles": []}}
    object_name, header = None, None
    infos = [(path, read_pile_file(path)) for path in paths]
    total = sum(len(info["piles"]) for _, info in infos)
    total = total if max_piles is None else min(total, max_piles)
    count = 0
    for path, info in infos:
        attrs = info["attrs"]
        if object_name not in (None, attrs["object"]):
            raise HmlfdError(f"{path} holds {attrs['object']} piles, the others {object_name}: one object per skill")
        object_name = attrs["object"]
        header = header or skill_header(attrs, cfg)
        if not info["piles"]:
            raise HmlfdError(f"{path} holds no piles")
        half = np.asarray(attrs["bin_inner_half_size"], dtype=float)
        if not np.allclose(half, header["bin_inner_half_size"]):
            raise HmlfdError(f"{path}: its bin is {2 * half[:2]} m inside, the first file's "
                             f"{2 * np.asarray(header['bin_inner_half_size'])[:2]}: one bin per skill")
        X_WBin, X_WC = np.asarray(attrs["bin_pose"]), np.asarray(attrs["camera_X_WC"])
        floor_in_bin = floor_height_in_bin(X_WC, X_WBin, attrs["floor_distance"])
        for name in info["piles"]:
            if count == total:
                break
            pile = load_pile(path, name)
            if pile["depth"].shape[:2] != (cfg.image_size, cfg.image_size):
                raise HmlfdError(f"{path}:{name}: depth image is {pile['depth'].shape[:2]}, "
                                 f"the {cfg.preset} preset expects {cfg.image_size}x{cfg.image_size}")
            if not np.all(np.isfinite(pile["depth"])):
                raise HmlfdError(f"{path}:{name}: depth image has NaN or inf")
            held_out = count % VALID_EVERY == VALID_EVERY - 1 or (total < VALID_EVERY and count == total - 1)
            part = split["valid" if held_out else "train"]
            part["piles"].append((path, name))
            count += 1
            heights = bin_height_map(pile["depth"], X_WC, attrs["camera_K"], X_WBin, half, floor_in_bin, cfg)
            part["x1"].append(heights)
            part["y1"].append(pile["grid"].reshape(-1).astype(np.float32))
            geometry = grasp_geometry(pile["poses"], attrs["grasp_pairs"], RigidTransform(X_WBin))
            ok = np.asarray(pile["usable"], dtype=bool)
            try:
                targets = cell_class_targets(ok, geometry, half, pile["cells"])
            except ValueError as e:
                raise HmlfdError(f"{path}:{name}: its labels disagree ({e}); relabel it with scripts/relabel_piles.py") from None
            cells_of_grasps = cell_of(geometry.centres[..., :2], half)[:2]
            for (r, c), target, (n, g) in zip(pile["cells"], targets, pile["grasp_of_cell"]):
                part["x2"].append(crop(heights, header["cell_pixels"][r, c], cfg.crop_size))
                part["y2"].append(target)
                part["h2"].append((geometry.centres[n, g, 2] - floor_in_bin) / cfg.height_scale)
                in_cell = ok & (cells_of_grasps[0] == r) & (cells_of_grasps[1] == c)
                part["truth"].append((r, c, np.column_stack([geometry.centres[in_cell][:, :2], geometry.yaws[in_cell]])))
    if count < 2:
        raise HmlfdError("need at least 2 piles to train and validate")
    for part in split.values():
        part["x1"] = (torch.from_numpy(np.stack(part["x1"])) if part["x1"]
                      else torch.zeros(0, 1, *map_shape(header["bin_inner_half_size"], cfg)))
        part["y1"] = torch.from_numpy(np.stack(part["y1"])) if part["y1"] else torch.zeros(0, GRID * GRID)
        part["x2"] = torch.from_numpy(np.stack(part["x2"])) if part["x2"] else torch.zeros(0, 1, cfg.crop_size, cfg.crop_size)
        part["y2"] = torch.from_numpy(np.stack(part["y2"])) if part["y2"] else torch.zeros(0, NUM_CLASSES)
        part["h2"] = torch.tensor(part["h2"], dtype=torch.float32)
    return object_name, split, half, header


def stage2_loss(output, target):
    """Softmax cross-entropy against the cell's class distribution (target[:, :486], see
    labels.cell_class_targets) plus the weighted L1 error of the grasp height (target[:, 486])."""
    logits, height = output
    return (nn.functional.cross_entropy(logits, target[:, :NUM_CLASSES])
            + HEIGHT_WEIGHT * nn.functional.l1_loss(height, target[:, NUM_CLASSES]))


@torch.no_grad()
def evaluate(stage1, stage2, part, cfg, half) -> dict:
    out = {}
    if len(part["x1"]):
        scores = stage1(part["x1"])
        predicted = torch.sigmoid(scores) > cfg.threshold
        truth = part["y1"] > 0.5
        tp = int((predicted & truth).sum())
        out["stage1_precision"] = tp / max(int(predicted.sum()), 1)
        out["stage1_recall"] = tp / max(int(truth.sum()), 1)
        # what a pick relies on: the best-scoring cell of a pile holds a usable grasp
        out["stage1_top_cell_positive"] = float(truth.gather(1, scores.argmax(dim=1, keepdim=True)).float().mean())
    if len(part["x2"]):
        logits, heights = stage2(part["x2"])
        classes = logits.argmax(dim=1).numpy()
        # the predicted class is one of the cell's usable grasps (any of them will do)
        out["stage2_top1_usable"] = float(np.mean(part["y2"].numpy()[np.arange(len(classes)), classes] > 0))
        out["stage2_height_error_mm"] = 1000 * cfg.height_scale * float((heights - part["h2"]).abs().mean())
        centre_err, yaw_err = [], []
        for cls, (r, c, grasps) in zip(classes, part["truth"]):  # to the nearest of the cell's usable grasps
            xy, yaw_hat = decode_class(cls, int(r), int(c), half)
            distance = np.hypot(grasps[:, 0] - xy[0], grasps[:, 1] - xy[1])
            d = np.abs(yaw_hat - grasps[:, 2]) % np.pi
            nearest = distance <= distance.min() + 1e-3  # a cup's rim pairs share its centre
            centre_err.append(distance.min())
            yaw_err.append(np.minimum(d, np.pi - d)[nearest].min())
        out["stage2_centre_error_mm"] = 1000 * float(np.mean(centre_err))
        out["stage2_yaw_error_deg"] = float(np.degrees(np.mean(yaw_err)))
    return out


# A proposal "hits" when a usable labelled grasp lies this close to it: the open fingers clear a
# nut's grasp pair by 6 mm a side, a nut's grasps lie 60 degrees apart, and the pads reach 10 mm.
HIT_CENTRE_MM, HIT_YAW_DEG, HIT_HEIGHT_MM = 5.0, 15.0, 5.0


def score_proposals(proposal, piles) -> dict:
    """How the whole skill (stage 1's cell, stage 2's centre, yaw and height, as GraspProposal
    picks them) does on labelled piles, without simulating: for each pile, the distance from the
    proposed grasp to the nearest usable labelled grasp, and whether its cell is a positive one.
    `hit_rate` asks for a labelled grasp within a few mm; `cell_positive_rate` only for the cell,
    and is what executed cup picks followed: on 50 held-out dense cup piles, 18 of 19 picks in a
    positive cell lifted a cup, 47 of 81 elsewhere (docs/grasping.md). The per-pile rows say which
    part missed. `piles`: (file, pile name) pairs."""
    rows, headers = [], {}
    for path, name in piles:
        if path not in headers:
            attrs = read_pile_file(path)["attrs"]
            headers[path] = (attrs, RigidTransform(np.asarray(attrs["bin_pose"])),
                             RigidTransform(np.asarray(attrs["camera_X_WC"])))
        attrs, X_WBin, X_WC = headers[path]
        pile = load_pile(path, name)
        X, score = proposal.propose(pile["depth"], X_WC)
        row = {"seed": int(pile["seed"]), "score": round(float(score), 4), "proposed": X is not None}
        ok = np.asarray(pile["usable"], dtype=bool)
        if X is not None:
            p_bin = X_WBin.inverse() @ X.translation()
            r, c, _ = cell_of(p_bin[:2], attrs["bin_inner_half_size"])
            row["cell_positive"] = bool(r >= 0 and pile["grid"][r, c])
        if X is not None and ok.any():
            geometry = grasp_geometry(pile["poses"], attrs["grasp_pairs"], X_WBin)
            x_axis = (X_WBin.inverse().rotation() @ X.rotation()).matrix()[:, 0]
            yaw = np.mod(np.arctan2(x_axis[1], x_axis[0]), np.pi)
            centres, yaws = geometry.centres[ok], geometry.yaws[ok]
            xy_mm = 1000 * np.hypot(*(centres[:, :2] - p_bin[:2]).T)
            d = np.abs(yaws - yaw) % np.pi
            yaw_deg = np.degrees(np.minimum(d, np.pi - d))
            dz_mm = 1000 * (p_bin[2] - centres[:, 2])
            k = int(np.argmin(xy_mm))  # the nearest usable grasp; a nut's others share its centre
            near = xy_mm <= HIT_CENTRE_MM
            row.update(centre_mm=round(float(xy_mm[k]), 2), height_mm=round(float(dz_mm[k]), 2),
                       yaw_deg=round(float(yaw_deg[near].min() if near.any() else yaw_deg[k]), 1),
                       hit=bool(np.any(near & (yaw_deg <= HIT_YAW_DEG) & (np.abs(dz_mm) <= HIT_HEIGHT_MM))))
        else:
            row["hit"] = False
        row.setdefault("cell_positive", False)
        rows.append(row)
    scored = [r for r in rows if "centre_mm" in r]
    return {
        "piles": len(rows), "hit_rate": float(np.mean([r["hit"] for r in rows])) if rows else 0.0,
        "cell_positive_rate": float(np.mean([r["cell_positive"] for r in rows])) if rows else 0.0,
        "median_centre_mm": float(np.median([r["centre_mm"] for r in scored])) if scored else None,
        "median_abs_height_mm": float(np.median([abs(r["height_mm"]) for r in scored])) if scored else None,
        "rows": rows,
    }


def train_gpn(paths, out_dir, preset="default", epochs=40, batch=32, lr=1e-3, seed=0, augment=True,
              max_piles: int | None = None) -> dict:
    if preset not in PRESETS:
        raise HmlfdError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    cfg = PRESETS[preset]
    start = time.perf_counter()
    object_name, split, half, header = load_training_data(paths, cfg, max_piles)
    train, valid = split["train"], split["valid"]
    if len(train["x2"]) == 0:
        raise HmlfdError("the training piles have no free grasp at all: nothing for stage 2 to learn")
    pixels = header.pop("cell_pixels")
    if not augment:
        header["mirror_flips"] = {}
    flips = header["mirror_flips"]  # the skill keeps them: GraspProposal averages over the mirrors it learned
    evaluated = dict(train)
    train = augment_with_mirrors(train, flips)
    torch.manual_seed(seed)
    stage1, stage2 = Stage1Net(cfg), Stage2Net(cfg)
    stage1.set_cell_pixels(pixels)
    # positives are rare (a few of 225 cells): weight them up so recall does not collapse
    pos = float(train["y1"].mean().clamp(min=1e-3))
    bce = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((1 - pos) / pos).clamp(max=20.0))
    losses1 = fit(stage1, train["x1"], train["y1"], bce, epochs, batch, lr, "GPN stage 1", seed)
    targets2 = torch.cat([train["y2"], train["h2"][:, None]], dim=1)  # class distribution, height
    losses2 = fit(stage2, train["x2"], targets2, stage2_loss, epochs, batch, lr, "GPN stage 2", seed)
    metrics = {
        "object": object_name, "preset": preset, "epochs": epochs,
        "train_piles": len(evaluated["x1"]), "valid_piles": len(valid["x1"]),
        "train_crops": len(evaluated["x2"]), "valid_crops": len(valid["x2"]),
        "augmented_mirrors": bool(flips),
        "final_loss": {"stage1": losses1[-1], "stage2": losses2[-1]},
        "train": evaluate(stage1, stage2, evaluated, cfg, half),
        "valid": evaluate(stage1, stage2, valid, cfg, half),
    }
    if valid["piles"]:  # the whole skill on the validation piles, as a pick would use it
        proposals = score_proposals(GraspProposal(cfg, stage1, stage2, header), valid["piles"])
        metrics["valid"].update({f"proposal_{key}": value for key, value in proposals.items() if key != "rows"})
    metrics["train_s"] = round(time.perf_counter() - start, 2)
    # what the GraspProposalSystem needs to turn a class into a pose: the bin, the camera
    meta = {"object": object_name, **header, "data": [str(p) for p in paths], "metrics": json.loads(json.dumps(metrics))}
    save_gpn(out_dir, replace(cfg), stage1, stage2, meta)
    write_text_atomically(Path(out_dir) / "metrics.json", json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


def main(argv=None) -> int:
    p = ArgumentParser(prog="train_gpn.py", description="Train the two-stage grasp proposal network (GPN) on "
                       "pile datasets from generate_piles.py and write a grasp skill folder (gpn.pt, metrics.json).",
                       epilog="Example: train_gpn.py --data nut_piles.h5 --out skills/nut")
    p.add_argument("--data", type=Path, action="append", required=True, help="pile dataset (repeatable)")
    p.add_argument("--out", type=Path, required=True, help="skill folder to write, e.g. skills/nut")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS))
    p.add_argument("--epochs", type=positive_int, default=40)
    p.add_argument("--batch", type=positive_int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-piles", type=positive_int, metavar="N",
                   help="train and validate on the first N piles of the files only (a learning curve from one file)")
    p.add_argument("--no-augment", action="store_true",
                   help="train on the piles as they are (default: also on the bin's three mirror images, and the "
                   "skill's proposals are then the mean over an image's mirrors)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line of stdout")
    args = p.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        raise HmlfdError(f"--out {args.out} exists and is not a folder")
    metrics = train_gpn(args.data, args.out, args.preset, args.epochs, args.batch, seed=args.seed,
                        augment=not args.no_augment, max_piles=args.max_piles)
    v = metrics["valid"]
    print(f"{metrics['object']} GPN ({args.preset}) on {metrics['train_piles']} piles in {metrics['train_s']:.0f} s -> "
          f"{args.out}; validation: " + ", ".join(f"{k} {val:.3g}" for k, val in v.items() if val is not None))
    if args.json:
        print_json(metrics)
    return 0


def cli() -> None:
    run(main)
