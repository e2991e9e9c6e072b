#!/usr/bin/env python3
"""Statistical segmentation baselines (sticky AR-HMM, PELT) scored against action types. See --help."""
from hmlfd.learning.segment_baselines import cli

if __name__ == "__main__":
    cli()
