#!/usr/bin/env python3
"""The main job: record, piles, grasp skills, policy, evaluation, report. See --help."""
from hmlfd.main_job import cli

if __name__ == "__main__":
    cli()
