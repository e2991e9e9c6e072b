#!/usr/bin/env python3
"""The hierarchy's closed-loop success against the number of demonstrations it learned from. See --help."""
from hmlfd.replay.demonstration_curve import cli

if __name__ == "__main__":
    cli()
