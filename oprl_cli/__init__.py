"""oprl: Orientation-Preserving Rewards' Balancing (OP-RL) experiment runner."""

__version__ = "0.1.0"
