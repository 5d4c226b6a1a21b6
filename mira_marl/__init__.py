"""mira-marl: MIRA (Model-based Imagined Rollouts Augmentation) and MARL baselines."""

__version__ = "0.1.0"
