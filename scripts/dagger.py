#!/usr/bin/env python3
"""DAgger rounds: roll out the policy, label its states with the teacher, retrain, evaluate (see hmlfd/replay/dagger.py)."""
from hmlfd.replay.dagger import cli

if __name__ == "__main__":
    cli()
