#!/usr/bin/env python3
"""Render wrist-camera views for the encoder's locating heads, without physics. See --help."""
from hmlfd.recording.views import cli

if __name__ == "__main__":
    cli()
