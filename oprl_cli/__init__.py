"""oprl: Orientation-Preserving Rewards' Balancing (OP-RL) experiment runner."""

import os

# Before torch loads its OpenMP runtime (libgomp reads this once, at load): idle OpenMP threads spin
# ~300,000 times by default before sleeping, and on Doom they spun on the cores the env workers needed.
# Measured on 2 cores (issue 8, A2C trainer, 24k env steps): 2 torch threads 1,248-1,258 env steps/s with
# the default spin vs 1,589-1,642 with 30,000 (1 thread: 1,195-1,316). A user's own setting wins.
os.environ.setdefault("GOMP_SPINCOUNT", "30000")

__version__ = "0.1.0"
