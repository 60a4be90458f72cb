"""Behaviours that write the motion command of the locomotion layer: the scripted baselines
(``baselines``), the onboard camera at the behaviour rate (``camera``), the behaviour layer over the frozen
locomotion DNN-CPG (``env``: the TorchRL env DDPG trains in), the learned obstacle behaviour (``policy``),
the subsumption of the search by it (``combined``) and their evaluation (``evaluation``)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (camera); must precede mujoco's GL import
