#!/usr/bin/env python3
"""Train a peer learner (robomimic BC-RNN, LeRobot ACT) with its own trainer on an export. See --help."""
from hmlfd.peers.commands import train_cli

if __name__ == "__main__":
    train_cli()
