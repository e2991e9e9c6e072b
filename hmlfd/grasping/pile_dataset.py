"""Pile datasets (HDF5): depth images, labels, object poses and seeds of generated piles.

  attrs                      scenario (YAML), object, grid, offsets, yaw_bins, bin_pose (4x4),
                             bin_inner_half_size, camera_X_WC (4x4), camera_K (3x3), hmlfd_version,
                             label_version (the rules of labels.py the labels follow)
  piles/pile_<i>/depth       (H,W,1) float32 metres, gzip
  piles/pile_<i>/label       (H,W,1) int16 render labels (object body labels), gzip
  piles/pile_<i>/poses       (N,7) object poses xyz + wxyz;  in_bin (N,) bool
  piles/pile_<i>/free        (N,G) bool: both fingertip cubes collision-free; usable (N,G) bool:
                             free, near-horizontal and the open fingers' way down clear
  piles/pile_<i>/grid        (15,15) uint8 stage-1 label
  piles/pile_<i>/cells       (K,2) int positive cells; classes (K,) int stage-2 labels;
                             grasp_of_cell (K,2) int (object, grasp)
  pile attrs                 seed, settle_time, settled

Piles are written in batches (every `flush_every` piles, by default each one, and at the end),
each batch atomically (copy, add, rename), so a killed run keeps every batch it finished.
"""

from pathlib import Path

import h5py
import numpy as np

from hmlfd import __version__
from hmlfd.errors import HmlfdError
from hmlfd.files import read_hdf5, updated_hdf5

# 1: fingertip cubes and tilt; 2: also the open fingers' way down (labels.fingers_clear).
LABEL_VERSION = 2
PILE_KEYS = ("depth", "label", "poses", "in_bin", "free", "usable", "grid", "cells", "classes", "grasp_of_cell")
IMAGE_KEYS = ("depth", "label")


def append_piles(path: Path, records: list, header: dict, start_new: bool = False) -> int:
    """Adds pile records (dicts with PILE_KEYS + seed, settle_time, settled) atomically.
    Returns the number of piles in the file afterwards."""
    with updated_hdf5(path, start_new) as (f, extends):
        if not extends:
            for key, value in header.items():
                f.attrs[key] = value
            f.attrs["hmlfd_version"] = __version__
            f.attrs["label_version"] = LABEL_VERSION
        piles = f.require_group("piles")
        for record in records:
            g = piles.create_group(f"pile_{len(piles)}")
            for key in PILE_KEYS:
                value = np.asarray(record[key])
                if key in IMAGE_KEYS:
                    g.create_dataset(key, data=value, compression="gzip", compression_opts=4)
                else:
                    g.create_dataset(key, data=value)
            for key in ("seed", "settle_time", "settled"):
                g.attrs[key] = record[key]
        count = len(piles)
    return count


def read_pile_file(path: Path, any_labels: bool = False) -> dict:
    """Header attrs, pile names and their seeds (in file order) of a pile dataset; a file that
    is not one, or (unless `any_labels`) one labelled by older rules, is a one-line error."""
    with read_hdf5(path, "pile dataset") as f:
        if "piles" not in f or "object" not in f.attrs:
            raise HmlfdError(f"{path} is an HDF5 file but not an hmlfd pile dataset")
        names = sorted(f["piles"].keys(), key=lambda n: int(n.split("_")[-1]))
        for name in names:
            missing = [k for k in PILE_KEYS if k not in f["piles"][name]]
            if missing:
                raise HmlfdError(f"{path}: {name} is incomplete (missing {missing})")
        seeds = [int(f["piles"][name].attrs["seed"]) for name in names]
        attrs = dict(f.attrs)
    version = int(attrs.get("label_version", 1))
    if version != LABEL_VERSION and not any_labels:
        raise HmlfdError(f"{path} has labels of version {version}, this hmlfd makes version {LABEL_VERSION}: "
                         f"run scripts/relabel_piles.py --data {path}")
    return {"attrs": attrs, "piles": names, "seeds": seeds}


def load_pile(path: Path, name: str) -> dict:
    with h5py.File(path, "r") as f:
        g = f["piles"][name]
        out = {key: g[key][()] for key in PILE_KEYS}
        out.update({key: g.attrs[key] for key in ("seed", "settle_time", "settled")})
        return out
