#!/usr/bin/env python3
"""One closed-loop episode of task 2, live in MeshCat or saved as HTML. See --help."""
from hmlfd.replay.replay_episode import cli

if __name__ == "__main__":
    cli()
