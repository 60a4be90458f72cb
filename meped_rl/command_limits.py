"""The hard bounds of any command range and the commands that stand still (standard library only: the env's
command module, the torch-only runner's metadata check and both locomotion layers read them)."""

#: No library gait walks backwards, and the trot turns in place at 1.3–1.5 rad/s at most (its fastest schedule
#: positions).
FORWARD_LIMITS = (0.0, 0.3)  # m/s
YAW_RATE_LIMITS = (-1.0, 1.0)  # rad/s

#: A command stands still when ``|v| < STAND_SPEED`` and ``|yaw_rate| < STAND_YAW_RATE``: about half of the
#: slowest trot's speed (0.024 m/s) and of the smallest steered yaw rate. The scripted gait controller stands there
#: (its stand gait) and so does the DNN-CPG behind the stance gate (``meped_rl.modules.stance``).
STAND_SPEED = 0.012  # m/s
STAND_YAW_RATE = 0.05  # rad/s
