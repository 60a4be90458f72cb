"""meped_rl: TorchRL-native DNN-CPG controller for the MePed quadruped (see SPEC.md)."""

__version__ = "0.1.0"
