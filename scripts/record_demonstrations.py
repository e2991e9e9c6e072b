#!/usr/bin/env python3
"""Record scripted demonstrations of task 2 into an HDF5 dataset. See --help."""
from hmlfd.recording.record import cli

if __name__ == "__main__":
    cli()
