#!/usr/bin/env python3
"""Recompute the GPN labels of pile files under the current label rules. See --help."""
from hmlfd.grasping.relabel import cli

if __name__ == "__main__":
    cli()
