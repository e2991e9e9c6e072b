#!/usr/bin/env python3
"""Plot a demonstration dataset (thesis figures 3.6-3.10) as PNG files. See --help."""
from hmlfd.recording.plots import cli

if __name__ == "__main__":
    cli()
