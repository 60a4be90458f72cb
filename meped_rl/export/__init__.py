"""Deployment artefacts of the DNN-CPG: writing and validating them, and the torch-only runner.

Import the sub-modules directly; this package imports nothing, so that the runner's import path
stays torch + numpy only (no TorchRL, tensordict, MuJoCo or dm-control):

- ``runner`` (torch, numpy): ``load_policy(path)`` for ``.pt`` (TorchScript) / ``.pt2`` (torch.export);
- ``metadata`` (stdlib): the metadata carried in every artefact;
- ``pipeline``, ``simulate``, ``recipe_config`` (export time, with the project installed): the deploy
  wrapper, the writers and ``export_policy``; the simulator loop and the closed-loop validation; the
  export recipe's config schema.

The serial link to the robot's Arduino is the package ``meped_rl.bridge``.
"""
