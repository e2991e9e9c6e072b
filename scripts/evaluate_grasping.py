#!/usr/bin/env python3
"""Execute grasps from piles with the UR10 + RG2: the GPN skill vs random and oracle baselines. See --help."""
from hmlfd.grasping.evaluate import cli

if __name__ == "__main__":
    cli()
