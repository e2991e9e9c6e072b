#!/usr/bin/env python3
"""Where a learned policy closes its gripper for the first grasp, against where the cup is. See --help."""
from hmlfd.replay.diagnose import cli

if __name__ == "__main__":
    cli()
