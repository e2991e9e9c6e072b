#!/usr/bin/env python3
"""Train the two-stage GPN on pile datasets into a grasp skill folder. See --help."""
from hmlfd.grasping.train import cli

if __name__ == "__main__":
    cli()
