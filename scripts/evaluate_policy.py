#!/usr/bin/env python3
"""Closed-loop evaluation of task 2: scripted teacher, LSTM alone, hierarchy. See --help."""
from hmlfd.replay.evaluate import cli

if __name__ == "__main__":
    cli()
