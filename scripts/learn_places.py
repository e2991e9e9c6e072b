#!/usr/bin/env python3
"""Learn the hierarchy's place skills from the demonstrations' release segments. See --help."""
from hmlfd.learning.places import cli

if __name__ == "__main__":
    cli()
