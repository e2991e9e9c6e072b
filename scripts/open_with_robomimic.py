#!/usr/bin/env python3
"""Open demonstration datasets with robomimic's own reader and print what it sees. See --help."""
from hmlfd.recording.robomimic_reader import cli

if __name__ == "__main__":
    cli()
