#!/usr/bin/env python3
"""Plot a demonstration dataset (thesis figures 3.6-3.10) as PNG files. See --help."""
from pathlib import Path

from hmlfd.cli import ArgumentParser, positive_int, run
from hmlfd.recording.plots import plot_dataset


def main(argv=None):
    p = ArgumentParser(prog="plot_demonstrations.py", description=__doc__)
    p.add_argument("--data", type=Path, required=True, help="dataset from record_demonstrations.py")
    p.add_argument("--out", type=Path, default=Path("runs/plots"), help="folder for the PNGs (default runs/plots)")
    p.add_argument("--num-paths", type=positive_int, default=5, help="demos drawn in the 3D path plot (default 5)")
    p.add_argument("--demo", help="demo for the time plots (default: the first)")
    args = p.parse_args(argv)
    if not args.data.is_file():
        p.error(f"--data {args.data}: no such file")
    for path in plot_dataset(args.data, args.out, args.num_paths, args.demo):
        print(path)


if __name__ == "__main__":
    run(main)
