"""The hard bounds of any command range (standard library only: the env's command module and the torch-only
runner's metadata check both read them)."""

#: No library gait walks backwards, and the trot turns in place at 1.3–1.5 rad/s at most (its fastest schedule
#: positions).
FORWARD_LIMITS = (0.0, 0.3)  # m/s
YAW_RATE_LIMITS = (-1.0, 1.0)  # rad/s
