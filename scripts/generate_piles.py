#!/usr/bin/env python3
"""Generate random piles of cups or nuts with their GPN labels into HDF5. See --help."""
from hmlfd.grasping.generate import cli

if __name__ == "__main__":
    cli()
