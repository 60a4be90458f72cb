"""Domain randomisation's payload: a load of a fraction of the robot's mass on the base."""

import mujoco
import numpy as np
import pytest

from meped_rl.assets import total_mass
from meped_rl.envs import load


def _standing_load(env, steps: int = 50) -> float:
    """Sum of the ground's normal contact forces (N) after standing ``steps`` control steps at zero targets."""
    for _ in range(steps):
        env.step_vector(np.zeros(8))
    m, d = env.physics.model.ptr, env.physics.data.ptr
    force = np.zeros(6)
    total = 0.0
    for i in range(d.ncon):
        mujoco.mj_contactForce(m, d, i, force)
        c = d.contact[i]
        if m.geom_bodyid[c.geom1] == 0 or m.geom_bodyid[c.geom2] == 0:  # robot on the world (ground)
            total += force[0] * abs(c.frame[2])  # the normal force's world-z part
    return total


def test_payload_adds_that_fraction_of_the_mass_and_the_ground_carries_it():
    nominal = total_mass("simplified")
    gravity = 9.81
    plain = load("walk", random=3)
    plain.reset()
    loaded = load("walk", random=3, randomization={"payload": (0.5, 0.5)})
    loaded.reset()
    m = loaded.physics.model.ptr
    # MuJoCo's own subtree mass after mj_setConst
    assert m.body_subtreemass[m.body("base").id] == pytest.approx(1.5 * nominal, rel=1e-9)
    assert _standing_load(plain) == pytest.approx(nominal * gravity, rel=0.05)
    assert _standing_load(loaded) == pytest.approx(1.5 * nominal * gravity, rel=0.05)


def test_payload_is_redrawn_from_the_nominal_model_each_episode():
    env = load("walk", random=0, randomization={"payload": (0.0, 0.5)})
    m = env.physics.model.ptr
    masses = []
    for _ in range(3):
        env.reset()
        masses.append(m.body_subtreemass[m.body("base").id] / total_mass("simplified"))
    assert all(1.0 <= x <= 1.5 for x in masses) and len(set(masses)) == 3


def test_payload_range_is_checked():
    with pytest.raises(ValueError, match="payload"):
        load("walk", randomization={"payload": (-0.1, 0.5)})
