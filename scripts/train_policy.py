#!/usr/bin/env python3
"""Algorithm 3: train the encoder and the combined LSTM on demonstrations into a policy bundle. See --help."""
from hmlfd.learning.train_policy import cli

if __name__ == "__main__":
    cli()
