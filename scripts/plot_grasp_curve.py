#!/usr/bin/env python3
"""A grasp skill's executed success against its training piles, from evaluate_grasping.py results. See --help."""
from hmlfd.grasping.curve import cli

if __name__ == "__main__":
    cli()
