"""flip_rl: TorchRL-native FLIP (flow-centric generative planning) for robot manipulation."""

__version__ = "0.1.0"
