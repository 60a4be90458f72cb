"""Deployment of the DNN-CPG to the MePed: artefacts, the torch-only runner, the serial bridge.

Import the sub-modules directly; this package imports nothing, so that the runner's import path
stays torch + numpy only (no TorchRL, tensordict, MuJoCo or dm-control):

- ``runner`` (torch, numpy): ``load_policy(path)`` for ``.pt`` (TorchScript) / ``.pt2`` (torch.export);
- ``metadata`` (stdlib): the metadata carried in every artefact;
- ``protocol`` (numpy), ``firmware_model``, ``serial_bridge`` (+ pyserial), ``fake_device``: the
  frames to the Arduino, the firmware's specified behaviour, the host side, a pty stand-in;
- ``deploy``, ``pipeline``, ``simulate`` (export time, with the project installed): the deploy
  wrapper, the writers, the closed-loop validation and the simulator loop;
- ``firmware_config``: generates ``firmware/meped_servo_bridge/joint_config.h`` from the MJCF.
"""
