#!/usr/bin/env python3
"""Export a demonstration dataset for LeRobot (a v3.0 dataset). See --help."""
from hmlfd.peers.commands import export_lerobot_cli

if __name__ == "__main__":
    export_lerobot_cli()
