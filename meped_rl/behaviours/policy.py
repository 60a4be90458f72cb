"""The learned obstacle-negotiation behaviour (report §4.4 behaviour 3): an MLP on the
range history, the beacon and a few proprioceptive keys (``meped_rl.behaviours.env.ACTOR_KEYS``) whose
tanh output is the normalised motion command of the frozen locomotion DNN-CPG.

- :class:`BehaviourMLP`: the network on tensors (``forward(obs) -> (action,)``, the tuple the DDPG update
  of ``meped_rl.training.ddpg`` indexes like the DNN-CPG core's), optionally with the homing prior below;
- :class:`BehaviourActor`: its TensorDict wrapper (``core``, ``transition_inputs``): what ``DDPGLoss``,
  the exploration noise and the collectors of ``meped_rl.training.ddpg`` drive;
- :func:`save_behaviour` / :func:`load_behaviour`: its weights file (``meped_rl.modules.weights``, kind
  "BehaviourMLP": the widths as its config; keys, hold steps, command box, locomotion checkpoint path beside);
- :class:`LearnedObstacleBehaviour`: the trained actor as a per-control-step module of
  ``meped_rl.behaviours.evaluation.run_layouts`` (same interface as the scripted baselines), building the
  same observation as ``BehaviourEnv`` at every ``hold_steps``-th call.

**[choose] The homing prior** (``prior=True``, the recipe's default): ``action = tanh(MLP(obs) + g(beacon))``
with the fixed pre-activation ``g = [HOMING_SPEED x (cos b - HOMING_COS), HOMING_YAW x b]`` (``b`` the
beacon's bearing) and the MLP's last layer zero at the start, so the untrained behaviour walks to the
beacon (yaw rate ~0.76 of the box's at b = 0.5 rad, full speed ahead, none beyond ~70 deg: the seek term of
the Braitenberg baseline) and DDPG learns what the beacon alone does not give -- the way round what the
range finder sees. Without it a 10-minute development run (55 000 behaviour steps) learnt neither homing
nor avoidance (progress ~10 % of the possible, no success): the 30-minute budget holds too few episodes
to discover homing by exploration as well.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from meped_rl.behaviours.baselines import EVERY, _ScriptedBehaviour
from meped_rl.behaviours.env import (
    ACTOR_KEYS,
    ECHO_KEY,
    HISTORY,
    MEMORY_ACTOR_KEYS,
    EchoMemory,
    check_command_box,
    command_from_action,
)
from meped_rl.envs.command import heading_yaw
from meped_rl.envs.tasks import CONTROL_TIMESTEP
from meped_rl.modules.encoders import mlp
from meped_rl.modules.weights import FORMAT, entry, load, save_weights, size_entry

LEGACY_FORMAT = "meped_rl.behaviour/2"  # the format before the weights format: still read (:func:`load_behaviour`)
HOMING_SPEED, HOMING_COS, HOMING_YAW = 3.0, 0.7, 2.0  # the homing prior's gains (module docstring)


class BehaviourMLP(nn.Module):
    """``action = tanh(MLP(obs) [+ g(beacon)])`` in ``[-1, 1]^2`` (ELU hidden layers; module docstring).

    ``beacon_at``: the index of the beacon's ``cos b`` in ``obs`` (``sin b`` follows), for the homing prior
    (``None``: no prior)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (64, 64), beacon_at: int | None = None) -> None:
        super().__init__()
        if obs_dim < 1 or not hidden or min(hidden) < 1:
            raise ValueError(f"need obs_dim >= 1 and hidden widths >= 1, got {obs_dim}, {list(hidden)}")
        if beacon_at is not None and not 0 <= beacon_at <= obs_dim - 2:
            raise ValueError(f"beacon_at must index cos b, sin b inside the {obs_dim} inputs, got {beacon_at}")
        self.obs_dim, self.hidden, self.action_dim = int(obs_dim), [int(h) for h in hidden], 2
        self.beacon_at = beacon_at
        self.net = mlp(self.obs_dim, self.hidden, self.action_dim)
        if beacon_at is not None:  # the untrained behaviour is the prior
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs: Tensor) -> tuple[Tensor]:
        pre = self.net(obs)
        if self.beacon_at is not None:
            cos_b, sin_b = obs[..., self.beacon_at], obs[..., self.beacon_at + 1]
            prior = torch.stack((HOMING_SPEED * (cos_b - HOMING_COS), HOMING_YAW * torch.atan2(sin_b, cos_b)), dim=-1)
            pre = pre + prior
        return (torch.tanh(pre),)


class BehaviourActor(TensorDictModuleBase):
    """Reads ``keys`` (flattened, concatenated in order), writes ``action``."""

    def __init__(self, core: BehaviourMLP, keys: Sequence[str] = ACTOR_KEYS, action_key: str = "action") -> None:
        super().__init__()
        self.core = core
        self.in_keys = list(keys)
        self.out_keys = [action_key]
        self.action_key = action_key

    def transition_inputs(self, tensordict: TensorDictBase) -> tuple[Tensor]:
        """The core's input ``(obs,)`` of every element of ``tensordict``."""
        lead = tensordict.batch_size
        return (torch.cat([tensordict.get(k).reshape(*lead, -1).to(torch.float32) for k in self.in_keys], dim=-1),)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.core(*self.transition_inputs(tensordict))[0])
        return tensordict


#: The actor key sets a behaviour may read: the original (range and action history) and with the echo memory.
KEY_SETS: dict[str, tuple[str, ...]] = {"history": ACTOR_KEYS, "echo_memory": MEMORY_ACTOR_KEYS}


def make_behaviour_actor(observation_spec: Any, hidden: Sequence[int] = (64, 64), prior: bool = True,
                         keys: Sequence[str] = ACTOR_KEYS) -> BehaviourActor:
    """A fresh :class:`BehaviourActor` on ``keys`` (one of :data:`KEY_SETS`) sized from a ``BehaviourEnv``'s
    observation spec, with the homing prior when ``prior``."""
    keys = tuple(keys)
    if keys not in KEY_SETS.values():
        raise ValueError(f"behaviour actor keys {list(keys)} are none of {[list(v) for v in KEY_SETS.values()]}")
    batch_dims = len(observation_spec.shape)
    sizes = [int(np.prod(observation_spec[k].shape[batch_dims:])) for k in keys]
    beacon_at = sum(sizes[:keys.index("beacon")]) if prior else None
    return BehaviourActor(BehaviourMLP(sum(sizes), hidden, beacon_at), keys)


def save_behaviour(path: str | Path, actor: BehaviourActor, hold_steps: int, command_low: Sequence[float],
                   command_high: Sequence[float], locomotion: str, metrics: dict[str, Any] | None = None) -> Path:
    """Write ``actor``'s network and what it needs to run (:func:`load_behaviour`) in the weights format
    (:func:`meped_rl.modules.weights.save_weights`: kind "BehaviourMLP", config ``obs_dim`` / ``hidden`` /
    ``beacon_at``; ``keys`` and :func:`behaviour_meta` beside), atomically; ``ValueError`` if ``path`` is a
    symlink or a directory."""
    core = actor.core
    meta = behaviour_meta(hold_steps, command_low, command_high, locomotion, metrics)
    return save_weights(path, core, "BehaviourMLP", behaviour_config(core), metrics=meta.pop("metrics"),
                        extra={"keys": list(actor.in_keys), **meta})


def behaviour_config(core: BehaviourMLP) -> dict[str, Any]:
    """The keyword arguments that rebuild ``core`` (a weights file's ``config``)."""
    return {"obs_dim": core.obs_dim, "hidden": core.hidden, "beacon_at": core.beacon_at}


#: How :func:`load_behaviour` checks the stored config (:data:`meped_rl.modules.weights.ConfigSpec`).
BEHAVIOUR_SPEC = {"obs_dim": "size", "hidden": "sizes", "beacon_at": (int, type(None))}


def _from_behaviour_v2(payload: dict[str, Any]) -> dict[str, Any]:
    """A :data:`LEGACY_FORMAT` payload (the widths at the top level) in the weights format."""
    config = {k: payload.pop(k) for k in BEHAVIOUR_SPEC if k in payload}
    return {**payload, "format": FORMAT, "kind": "BehaviourMLP", "config": config}


def behaviour_meta(hold_steps: int, command_low: Sequence[float], command_high: Sequence[float], locomotion: str,
                   metrics: dict[str, Any] | None) -> dict[str, Any]:
    """The entries a behaviour checkpoint stores beside the weights (:func:`read_behaviour_meta`)."""
    return {"hold_steps": int(hold_steps), "command_low": [float(x) for x in command_low],
            "command_high": [float(x) for x in command_high], "locomotion": str(locomotion),
            "metrics": metrics or {}}


def read_behaviour_meta(payload: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """``hold_steps``, ``command_low`` / ``command_high``, ``locomotion`` and ``metrics`` of the behaviour
    checkpoint ``path``, checked: a positive integer, a command box :func:`check_command_box` accepts, a path,
    a dict; ``ValueError`` naming the file and the entry otherwise."""
    hold_steps = size_entry(payload, path, "hold_steps")
    low = entry(payload, path, "command_low", list)
    high = entry(payload, path, "command_high", list)
    if not all(type(x) in (int, float) for x in (*low, *high)):
        raise ValueError(f"{str(path)!r}: entries 'command_low' / 'command_high' must list numbers, got {low!r:.80} "
                         f"and {high!r:.80}")
    try:
        check_command_box(low, high)
    except ValueError as err:
        raise ValueError(f"{str(path)!r}: entries 'command_low' / 'command_high': {err}") from None
    return {"hold_steps": hold_steps, "command_low": low, "command_high": high,
            "locomotion": entry(payload, path, "locomotion", str),
            "metrics": entry(payload, path, "metrics", dict)}


def load_behaviour(path: str | Path) -> tuple[BehaviourActor, dict[str, Any]]:
    """The actor saved at ``path`` (:func:`save_behaviour`, or :data:`LEGACY_FORMAT`) and its metadata
    (``hold_steps``, ``command_low``/``high``, ``locomotion``, ``metrics``: :func:`read_behaviour_meta`).

    ``FileNotFoundError`` for a missing file; ``ValueError`` naming the file (and the entry or the tensor's key)
    for anything else: what :func:`meped_rl.modules.weights.load` refuses (file checks, format and kind, config
    entries :data:`BEHAVIOUR_SPEC`, weights that are non-finite, absurd or do not fit the stored widths), a
    missing or mistyped entry beside them, keys of none of :data:`KEY_SETS`.
    """
    path = Path(path)
    core, payload = load(path, lambda c: BehaviourMLP(c["obs_dim"], c["hidden"], c["beacon_at"]), "BehaviourMLP",
                         "behaviour", spec=BEHAVIOUR_SPEC, legacy={LEGACY_FORMAT: _from_behaviour_v2})
    keys = entry(payload, path, "keys", list)
    if tuple(keys) not in KEY_SETS.values():
        raise ValueError(f"{str(path)!r}: entry 'keys' is {keys!r:.200}, this version builds one of "
                         f"{[list(v) for v in KEY_SETS.values()]}")
    meta = read_behaviour_meta(payload, path)
    actor = BehaviourActor(core, keys)
    actor.eval()
    return actor, meta


class LearnedObstacleBehaviour(_ScriptedBehaviour):
    """The trained actor deciding every :data:`~meped_rl.behaviours.baselines.EVERY` control steps on the
    observation ``BehaviourEnv`` builds (range and action histories of the decisions, beacon, gyro, and the
    echo memory, for an actor that reads it: dead-reckoned at every control step from the IMU's heading and
    the held command, as in the env); reads ``range``, ``beacon``, ``angular_velocity``, ``is_init`` (and
    ``orientation`` with the echo memory); writes ``command``."""

    in_keys = ["range", "beacon", "angular_velocity", "is_init"]

    def __init__(self, num_envs: int, actor: BehaviourActor, meta: dict[str, Any]) -> None:
        super().__init__(num_envs)
        if meta["hold_steps"] != EVERY:
            raise ValueError(f"the behaviour was trained holding each command {meta['hold_steps']} control steps; "
                             f"the evaluation decides every {EVERY}")
        self.actor = actor
        self.low, self.high = check_command_box(meta["command_low"], meta["command_high"])
        self.range = np.zeros((num_envs, HISTORY), dtype=np.float32)
        self.actions = np.zeros((num_envs, HISTORY, 2), dtype=np.float32)
        self.fresh = np.ones(num_envs, dtype=bool)
        self.memory = EchoMemory(num_envs) if ECHO_KEY in actor.in_keys else None

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.actions[rows] = 0.0
        self.fresh[rows] = True

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """With the echo memory: restart it for the robots marked ``is_init`` (all at the first call without
        the key) at the IMU's heading, and dead-reckon the control step that led to ``tensordict`` (the held
        command, the heading now) for the others; then decide as the scripted behaviours do."""
        if self.memory is not None:
            if "orientation" not in tensordict.keys():
                raise KeyError("the echo-memory behaviour reads 'orientation' (the IMU's quaternion) every control "
                               "step; pass it with the range")
            heading = heading_yaw(tensordict.get("orientation").double().numpy())
            is_init = tensordict.get("is_init", None)
            init = (np.full(self.num_envs, self.calls == 0) if is_init is None
                    else is_init.reshape(self.num_envs).numpy().astype(bool))
            self.memory.reset(init, heading[init])
            self.memory.integrate(self.command[:, 0], heading, CONTROL_TIMESTEP, rows=~init)
        return super().forward(tensordict)

    def decide(self, tensordict: TensorDictBase) -> None:
        reading = tensordict.get("range").reshape(self.num_envs).numpy()
        self.range[:, :-1] = self.range[:, 1:]
        self.range[:, -1] = reading
        self.range[self.fresh] = reading[self.fresh, None]
        self.fresh[:] = False
        obs = tensordict.select("beacon", "angular_velocity").clone()
        obs.set("range_history", torch.from_numpy(self.range.copy()))
        obs.set("action_history", torch.from_numpy(self.actions.reshape(self.num_envs, -1).copy()))
        if self.memory is not None:
            self.memory.record(reading)
            obs.set(ECHO_KEY, torch.from_numpy(self.memory.observation()))
        with torch.no_grad():
            action = self.actor(obs)["action"].clamp(-1.0, 1.0)
        self.actions[:, :-1] = self.actions[:, 1:]
        self.actions[:, -1] = action.numpy()
        self.command[:] = command_from_action(action, self.low, self.high).double().numpy()
