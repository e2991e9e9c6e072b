#!/usr/bin/env python3
"""Export a demonstration dataset for robomimic's trainer. See --help."""
from hmlfd.peers.commands import export_robomimic_cli

if __name__ == "__main__":
    export_robomimic_cli()
