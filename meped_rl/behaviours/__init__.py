"""Behaviours of issue 11 that write the motion command of the locomotion layer: the scripted baselines
(``baselines``), the onboard camera at the behaviour rate (``camera``) and their evaluation
(``evaluation``). The learned behaviour networks will join them."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (camera); must precede mujoco's GL import
