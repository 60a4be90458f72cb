"""The learned object search of issue 11 (report §3.2.3, §4.4 behaviour 4): the DNN-CPG's convolutional
``VisionEncoder`` on the head camera, a behaviour MLP writing the frozen locomotion DNN-CPG's command.

- :class:`ObjectDetector`: ``VisionEncoder(pooling="spatial_softmax")`` and a linear head: a frame ``uint8
  [..., 48, 64, 3]`` -> ``[visible logit, bearing (rad), distance (m)]`` of the red ball, trained
  supervised (:func:`train_detector`) on frames rendered along walking rollouts (:func:`collect_frames`)
  and labelled by the simulator: ``visible`` from the camera's pinhole projection and a ray cast
  (``HeadCameras.project``), bearing and distance from the ball's position in the base's heading frame
  (``object_privileged``). Privileged labels at training time only: at run time it reads pixels.
- :class:`SearchMemory`: what the actor reads, built the same way in training (:class:`SearchEnv`) and in
  the evaluation (:class:`LearnedSearchBehaviour`): the detector's ``[p, b, d]`` over the last
  :data:`HISTORY` frames (``vision_history``, oldest first), the range and action histories, the time since
  the detector last saw the ball (``unseen``, s, from the episode start before the first sighting) and the
  gyro. No key holds the ball's position.
- :class:`SearchEnv`: the behaviour layer ``meped_rl.behaviours.env.BehaviourLayerEnv`` on the ``search`` task
  (a behaviour step holds the command :data:`~meped_rl.behaviours.env.HOLD_STEPS` control steps of the frozen
  DNN-CPG) with a :class:`CameraSensor`: the camera frame ``pixels`` rendered at every behaviour step (5 Hz),
  the :class:`SearchMemory` keys and, for a critic only, ``object_privileged`` = ``[cos b, sin b, d, visible]``.
  Reward: ``meped_rl.envs.arena.behaviour_reward`` with progress = the fall of the ball's distance, the
  collision term per behaviour step in contact.
- :class:`SearchMLP`: ``action = tanh(MLP(obs) + prior(obs))``, the MLP's last layer zero at the start.

**[choose] The search prior** (:func:`search_prior`, a fixed pre-activation of the two commands, from the
actor's own inputs): while the detector sees the ball (``p > 0.5``) home on its predicted bearing (the
obstacle behaviour's homing gains); after a close-up sighting (``d < LOST_CLOSE`` m, the ball leaves the
bottom of the 64x48 view about 0.2 m from the base) walk straight on for :data:`MEMORY` s; otherwise
scan: turn in place (left) for one revolution (:data:`SCAN_TIME`), then walk straight :data:`WANDER_WALK`
s and turn :data:`WANDER_TURN` s in turn (a new view from elsewhere: the ball may hide behind an obstacle),
turning in place instead while the range finder reads below :data:`AVOID` m. The ball starts 60-180 deg
off the heading, so the first scan finds it within 2.1-6.3 s unless an obstacle hides it. DDPG learns the
MLP on top (``recipes/train_search.py``) and the evaluation measures both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.data import Bounded, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from meped_rl.behaviours.baselines import DECISION_DT, EVERY, _ScriptedBehaviour
from meped_rl.behaviours.camera import CAMERA_SIZE, HeadCameras
from meped_rl.behaviours.env import (
    COMMAND_HIGH,
    COMMAND_LOW,
    HISTORY,
    HOLD_STEPS,
    BehaviourLayerEnv,
    Sensor,
    check_command_box,
    command_from_action,
)
from meped_rl.behaviours.policy import (
    HOMING_COS,
    HOMING_SPEED,
    HOMING_YAW,
    BehaviourActor,
    behaviour_meta,
    read_behaviour_meta,
)
from meped_rl.envs.arena import BEHAVIOUR_TIME_LIMIT, REWARD_TERMS, RewardWeights
from meped_rl.modules.encoders import VisionEncoder, mlp
from meped_rl.modules.weights import FORMAT, entry, load, save_weights

#: The formats before the weights format (``meped_rl.modules.weights``): still read.
DETECTOR_FORMAT = "meped_rl.search_detector/1"
SEARCH_FORMAT = "meped_rl.search_behaviour/1"
VISION = 3  # [p visible, bearing, distance] per frame
ACTOR_KEYS: tuple[str, ...] = ("vision_history", "unseen", "range_history", "action_history", "angular_velocity")
PRIVILEGED_KEYS: tuple[str, ...] = ("object_privileged",)
UNSEEN_SCALE = 10.0  # s: ``unseen`` enters the MLP divided by this
# the prior's constants (module docstring): s, m, s, s, s, m; pre-activations (tanh(3) = 0.995: a full command)
MEMORY, LOST_CLOSE, SCAN_TIME, WANDER_WALK, WANDER_TURN, AVOID = 1.6, 0.5, 12.6, 5.0, 3.0, 0.35
FULL = 3.0


# ---- perception ----------------------------------------------------------------------------------------
def to_image(pixels: Tensor) -> Tensor:
    """``uint8 [..., H, W, 3]`` -> float ``[..., 3, H, W]`` in 0..1 (``VisionEncoder``'s layout)."""
    return pixels.to(torch.float32).movedim(-1, -3) / 255.0


class ObjectDetector(nn.Module):
    """``forward(pixels uint8 [..., H, W, 3]) -> [..., 3]``: the ball's visibility logit, bearing (rad, left
    positive, in the base's heading frame) and distance (m) from the base (module docstring)."""

    def __init__(self, embedding: int = 32) -> None:
        super().__init__()
        self.embedding = int(embedding)
        self.encoder = VisionEncoder(3, self.embedding, pooling="spatial_softmax")
        self.head = nn.Sequential(nn.ELU(), nn.Linear(self.embedding, VISION))

    def forward(self, pixels: Tensor) -> Tensor:
        return self.head(self.encoder(to_image(pixels)))

    @torch.no_grad()
    def features(self, pixels: Tensor) -> Tensor:
        """``[..., 3]`` = ``[p, bearing, distance]``: the visibility probability, the bearing clamped to
        ``[-pi, pi]`` and the distance to ``>= 0`` (what the actor reads)."""
        out = self(pixels)
        return torch.stack((torch.sigmoid(out[..., 0]), out[..., 1].clamp(-math.pi, math.pi),
                            out[..., 2].clamp(min=0.0)), dim=-1)


def detector_loss(output: Tensor, labels: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Binary cross-entropy of visibility plus, on the frames where the ball is visible, the squared errors
    of bearing (rad) and distance (m); ``labels [N, 3]`` = ``[visible, bearing, distance]``."""
    visible = labels[:, 0]
    bce = nn.functional.binary_cross_entropy_with_logits(output[:, 0], visible)
    weight = visible / visible.sum().clamp(min=1.0)
    bearing = (weight * (output[:, 1] - labels[:, 1]) ** 2).sum()
    distance = (weight * (output[:, 2] - labels[:, 2]) ** 2).sum()
    return bce + bearing + distance, {"bce": bce.item(), "bearing_mse": bearing.item(), "distance_mse": distance.item()}


def detector_metrics(detector: ObjectDetector, pixels: Tensor, labels: Tensor, batch: int = 512) -> dict[str, float]:
    """Visibility accuracy and, on frames with the ball visible, the bearing's and distance's mean absolute
    errors (deg, m) of ``detector`` on labelled frames."""
    outs = torch.cat([detector.features(pixels[k:k + batch]) for k in range(0, len(pixels), batch)])
    visible = labels[:, 0] > 0.5
    predicted = outs[:, 0] > 0.5
    both = visible & predicted
    return {"frames": len(labels), "visible_fraction": float(visible.float().mean()),
            "accuracy": float((predicted == visible).float().mean()),
            "recall": float(both.sum() / visible.sum().clamp(min=1)),
            "precision": float(both.sum() / predicted.sum().clamp(min=1)),
            "bearing_mae_deg": math.degrees(float((outs[both, 1] - labels[both, 1]).abs().mean())) if both.any()
            else math.nan,
            "distance_mae_m": float((outs[both, 2] - labels[both, 2]).abs().mean()) if both.any() else math.nan}


def train_detector(pixels: Tensor, labels: Tensor, epochs: int = 20, batch_size: int = 64, lr: float = 2e-3,
                   seed: int = 0, embedding: int = 32) -> tuple[ObjectDetector, list[dict[str, float]]]:
    """A fresh :class:`ObjectDetector` fitted by Adam on ``pixels uint8 [N, H, W, 3]`` / ``labels [N, 3]``
    (:func:`detector_loss`), seeded; returns it in eval mode and the mean loss terms of each epoch."""
    if pixels.ndim != 4 or pixels.shape[-1] != 3 or labels.shape != (len(pixels), VISION):
        raise ValueError(f"need pixels [N, H, W, 3] and labels [N, 3], got {list(pixels.shape)}, {list(labels.shape)}")
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    detector = ObjectDetector(embedding)
    optimiser = torch.optim.Adam(detector.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs)
    history = []
    for _ in range(epochs):
        order = torch.randperm(len(pixels), generator=generator)
        terms: list[dict[str, float]] = []
        for k in range(0, len(order), batch_size):
            rows = order[k:k + batch_size]
            loss, parts = detector_loss(detector(pixels[rows]), labels[rows])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            terms.append(parts)
        schedule.step()
        history.append({key: float(np.mean([t[key] for t in terms])) for key in terms[0]})
    detector.eval()
    return detector, history


def save_detector(path: str | Path, detector: ObjectDetector, metrics: dict[str, Any] | None = None) -> Path:
    """Write ``detector`` (:func:`load_detector`) in the weights format
    (:func:`meped_rl.modules.weights.save_weights`: kind "ObjectDetector", config ``embedding``), atomically;
    ``ValueError`` if ``path`` is a symlink or a directory."""
    return save_weights(path, detector, "ObjectDetector", {"embedding": detector.embedding}, metrics=metrics)


def _from_detector_v1(payload: dict[str, Any]) -> dict[str, Any]:
    """A :data:`DETECTOR_FORMAT` payload (``embedding`` at the top level) in the weights format."""
    config = {"embedding": payload.pop("embedding")} if "embedding" in payload else {}
    return {**payload, "format": FORMAT, "kind": "ObjectDetector", "config": config}


def load_detector(path: str | Path) -> ObjectDetector:
    """The detector saved at ``path`` (:func:`save_detector`, or :data:`DETECTOR_FORMAT`), in eval mode, no
    gradients.

    ``FileNotFoundError`` for a missing file; ``ValueError`` naming the file (and the entry or the tensor's key)
    for anything else :func:`meped_rl.modules.weights.load` refuses: file checks, format and kind, a missing or
    mistyped ``embedding`` (in ``[1, MAX_STORED_SIZE]``) / ``state_dict`` / ``metrics``, weights that are
    non-finite, absurd or do not fit.
    """
    detector, _ = load(path, lambda c: ObjectDetector(c["embedding"]), "ObjectDetector", "object detector",
                       spec={"embedding": "size"}, legacy={DETECTOR_FORMAT: _from_detector_v1})
    detector.eval()
    detector.requires_grad_(False)
    return detector


# ---- the actor's inputs ----------------------------------------------------------------------------------
class SearchMemory:
    """The actor's observation of ``num_envs`` robots, one :meth:`push` per behaviour decision (module
    docstring); :meth:`restart` starts robots' episodes (histories filled with the first reading)."""

    def __init__(self, num_envs: int) -> None:
        self.vision = np.zeros((num_envs, HISTORY, VISION), dtype=np.float32)
        self.range = np.zeros((num_envs, HISTORY), dtype=np.float32)
        self.actions = np.zeros((num_envs, HISTORY, 2), dtype=np.float32)
        self.unseen = np.zeros(num_envs, dtype=np.float32)

    def restart(self, rows: np.ndarray, reading: np.ndarray, vision: np.ndarray) -> None:
        """Robots ``rows`` (index or mask) start with range ``reading [B]`` and detector output ``vision [B, 3]``
        (all robots' current values; only ``rows`` are read)."""
        self.range[rows] = reading[rows, None]
        self.vision[rows] = vision[rows, None, :]
        self.actions[rows] = 0.0
        self.unseen[rows] = 0.0

    def push(self, reading: np.ndarray, vision: np.ndarray) -> None:
        """A new decision's range ``[B]`` and detector output ``[B, 3]``."""
        self.range = np.roll(self.range, -1, axis=1)
        self.range[:, -1] = reading
        self.vision = np.roll(self.vision, -1, axis=1)
        self.vision[:, -1] = vision
        self.unseen = np.where(vision[:, 0] > 0.5, 0.0, self.unseen + DECISION_DT).astype(np.float32)

    def act(self, action: np.ndarray) -> None:
        """The action ``[B, 2]`` just taken."""
        self.actions = np.roll(self.actions, -1, axis=1)
        self.actions[:, -1] = np.clip(action, -1.0, 1.0)

    def observation(self) -> dict[str, Tensor]:
        n = len(self.range)
        return {"vision_history": torch.from_numpy(self.vision.reshape(n, -1).copy()),
                "unseen": torch.from_numpy(self.unseen[:, None] / UNSEEN_SCALE),
                "range_history": torch.from_numpy(self.range.copy()),
                "action_history": torch.from_numpy(self.actions.reshape(n, -1).copy())}


def search_prior(vision: Tensor, unseen: Tensor, reading: Tensor) -> Tensor:
    """The prior's pre-activation ``[..., 2]`` (module docstring) from ``vision [..., HISTORY, 3]``, ``unseen
    [...]`` (s) and the last range ``reading [...]`` (m)."""
    p, bearing = vision[..., -1, 0], vision[..., -1, 1]
    homing = torch.stack((HOMING_SPEED * (torch.cos(bearing) - HOMING_COS), HOMING_YAW * bearing), dim=-1)
    window = vision[..., -int(round(MEMORY / DECISION_DT)):, :]
    sighted = torch.where(window[..., 0] > 0.5, window[..., 2], torch.full_like(window[..., 2], math.inf))
    close = sighted.min(dim=-1).values < LOST_CLOSE  # a close-up sighting within MEMORY s
    straight = torch.stack((torch.full_like(p, FULL), torch.zeros_like(p)), dim=-1)
    turn = torch.stack((torch.full_like(p, -FULL), torch.full_like(p, FULL)), dim=-1)
    phase = torch.remainder(unseen - SCAN_TIME, WANDER_WALK + WANDER_TURN)
    walking = (unseen >= SCAN_TIME) & (phase < WANDER_WALK) & (reading >= AVOID)
    out = torch.where((close | walking)[..., None], straight, turn)
    return torch.where((p > 0.5)[..., None], homing, out)


class SearchMLP(nn.Module):
    """``action = tanh(MLP(obs) [+ search_prior])`` in ``[-1, 1]^2`` from the flat observation of
    :data:`ACTOR_KEYS` (in that order: ``HISTORY x 3`` vision, 1 unseen, ``HISTORY`` range, ``2 HISTORY``
    actions, 3 gyro); ``prior``: add :func:`search_prior` and start the MLP's last layer at zero."""

    obs_dim = HISTORY * VISION + 1 + HISTORY + 2 * HISTORY + 3

    def __init__(self, hidden: Sequence[int] = (64, 64), prior: bool = True) -> None:
        super().__init__()
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden widths must be >= 1, got {list(hidden)}")
        self.hidden, self.prior, self.action_dim = [int(h) for h in hidden], bool(prior), 2
        self.net = mlp(self.obs_dim, self.hidden, self.action_dim)
        if self.prior:
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs: Tensor) -> tuple[Tensor]:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"SearchMLP reads {self.obs_dim} inputs, got {obs.shape[-1]}")
        n_vision = HISTORY * VISION
        pre = self.net(obs)
        if self.prior:
            vision = obs[..., :n_vision].reshape(*obs.shape[:-1], HISTORY, VISION)
            unseen = obs[..., n_vision] * UNSEEN_SCALE
            reading = obs[..., n_vision + HISTORY]
            pre = pre + search_prior(vision, unseen, reading)
        return (torch.tanh(pre),)


def make_search_actor(hidden: Sequence[int] = (64, 64), prior: bool = True) -> BehaviourActor:
    """A fresh search actor: :class:`SearchMLP` in a ``BehaviourActor`` reading :data:`ACTOR_KEYS`."""
    return BehaviourActor(SearchMLP(hidden, prior), ACTOR_KEYS)


def save_search(path: str | Path, actor: BehaviourActor, detector: str | Path, hold_steps: int,
                command_low: Sequence[float], command_high: Sequence[float], locomotion: str,
                metrics: dict[str, Any] | None = None) -> Path:
    """Write the search actor's network and what it runs with (:func:`load_search`) in the weights format
    (:func:`meped_rl.modules.weights.save_weights`: kind "SearchMLP", config ``hidden`` / ``prior``; beside it
    ``keys``, the detector's checkpoint path, hold steps, command box, locomotion checkpoint path), atomically;
    ``ValueError`` if ``path`` is a symlink or a directory."""
    core = actor.core
    meta = behaviour_meta(hold_steps, command_low, command_high, locomotion, metrics)
    return save_weights(path, core, "SearchMLP", {"hidden": core.hidden, "prior": core.prior},
                        metrics=meta.pop("metrics"),
                        extra={"keys": list(actor.in_keys), "detector": str(detector), **meta})


#: How :func:`load_search` checks the stored config (:data:`meped_rl.modules.weights.ConfigSpec`).
SEARCH_SPEC = {"hidden": "sizes", "prior": bool}


def _from_search_v1(payload: dict[str, Any]) -> dict[str, Any]:
    """A :data:`SEARCH_FORMAT` payload (the widths and prior at the top level) in the weights format."""
    config = {k: payload.pop(k) for k in SEARCH_SPEC if k in payload}
    return {**payload, "format": FORMAT, "kind": "SearchMLP", "config": config}


def load_search(path: str | Path) -> tuple[BehaviourActor, dict[str, Any]]:
    """The search actor saved at ``path`` (:func:`save_search`, or :data:`SEARCH_FORMAT`) and its metadata
    (``detector``, the detector checkpoint's path, and those of
    :func:`meped_rl.behaviours.policy.read_behaviour_meta`).

    ``FileNotFoundError`` for a missing file; ``ValueError`` naming the file (and the entry or the tensor's key)
    for anything else: what :func:`meped_rl.modules.weights.load` refuses (file checks, format and kind, config
    entries :data:`SEARCH_SPEC`, weights that are non-finite, absurd or do not fit), a missing or mistyped
    entry beside them, keys other than :data:`ACTOR_KEYS`.
    """
    core, payload = load(path, lambda c: SearchMLP(c["hidden"], c["prior"]), "SearchMLP", "search behaviour",
                         spec=SEARCH_SPEC, legacy={SEARCH_FORMAT: _from_search_v1})
    keys = entry(payload, path, "keys", list)
    if keys != list(ACTOR_KEYS):
        raise ValueError(f"{str(path)!r}: entry 'keys' is {keys!r:.200}, this version builds {list(ACTOR_KEYS)}")
    meta = {"detector": entry(payload, path, "detector", str), **read_behaviour_meta(payload, path)}
    actor = BehaviourActor(core, ACTOR_KEYS)
    actor.eval()
    return actor, meta


# ---- the behaviour env -----------------------------------------------------------------------------------
class CameraSensor(Sensor):
    """The search's perception (module docstring) on the ``search`` task: the head camera's frame ``pixels``
    (rendered at every reset and behaviour step), ``range_history``, ``action_history``, ``angular_velocity``,
    with a ``detector`` also ``vision_history`` and ``unseen`` (:class:`SearchMemory`), and for a critic
    ``object_privileged`` = ``[cos b, sin b, d, visible]``. ``detector``: an :class:`ObjectDetector`, or
    ``None``: no ``vision_history`` / ``unseen`` keys (e.g. to collect its training frames)."""

    task, goal, reward_terms = "search", "object_privileged", REWARD_TERMS
    latched = ("angular_velocity", "range", "object_privileged")

    def __init__(self, detector: ObjectDetector | None = None) -> None:
        self.detector = detector

    def bind(self, inner: EnvBase) -> None:
        self.cameras = HeadCameras(inner)
        self.n = inner.batch_size[0]
        self.memory = SearchMemory(self.n)

    def specs(self) -> dict[str, TensorSpec]:
        n = self.n
        obs = {"pixels": Bounded(0, 255, shape=(n, *CAMERA_SIZE, 3), dtype=torch.uint8),
               "range_history": Unbounded(shape=(n, HISTORY)),
               "action_history": Bounded(-1.0, 1.0, shape=(n, 2 * HISTORY)),
               "angular_velocity": Unbounded(shape=(n, 3)), "object_privileged": Unbounded(shape=(n, 4))}
        if self.detector is not None:
            obs |= {"vision_history": Unbounded(shape=(n, HISTORY * VISION)), "unseen": Unbounded(shape=(n, 1))}
        return obs

    def _look(self) -> np.ndarray:
        """Render every robot's frame, note the ball's ``visible`` flag (``HeadCameras.project``); returns the
        detector's output (zeros without one)."""
        self.pixels = self.cameras.render()
        self.visible = self.cameras.project("object")[:, 0]
        return (self.detector.features(self.pixels).numpy() if self.detector is not None
                else np.zeros((self.n, VISION), dtype=np.float32))

    def reset(self, rows: np.ndarray, latched: dict[str, Tensor]) -> None:
        self.memory.restart(rows, latched["range"][:, 0].numpy(), self._look())

    def end_step(self, action: np.ndarray, latched: dict[str, Tensor]) -> None:
        self.memory.push(latched["range"][:, 0].numpy(), self._look())
        self.memory.act(action)

    def observation(self, latched: dict[str, Tensor]) -> dict[str, Tensor]:
        memory = self.memory.observation()
        out = {"pixels": self.pixels, "range_history": torch.from_numpy(self.memory.range.copy()),
               "action_history": memory["action_history"], "angular_velocity": latched["angular_velocity"].clone(),
               "object_privileged": torch.cat((latched["object_privileged"],
                                               torch.as_tensor(self.visible[:, None], dtype=torch.float32)), -1)}
        if self.detector is not None:
            out |= {"vision_history": memory["vision_history"], "unseen": memory["unseen"]}
        return out

    def close(self) -> None:
        self.cameras.close()


class SearchEnv(BehaviourLayerEnv):
    """Behaviour steps of the ``search`` task over the frozen locomotion DNN-CPG, with the camera (module
    docstring): ``meped_rl.behaviours.env.BehaviourLayerEnv`` on a :class:`CameraSensor` of ``detector``,
    collisions paid per behaviour step in contact. The other arguments are ``BehaviourLayerEnv``'s (the training
    seeds checked unless ``training=False``)."""

    def __init__(self, locomotion: str | Path | nn.Module, detector: ObjectDetector | None = None,
                 num_envs: int = 1, seed: int = 0, variant: str = "simplified", hold_steps: int = HOLD_STEPS,
                 time_limit: float = BEHAVIOUR_TIME_LIMIT, command_low: Sequence[float] = COMMAND_LOW,
                 command_high: Sequence[float] = COMMAND_HIGH,
                 weights: RewardWeights | Mapping[str, float] | None = None, collision_ends_episode: bool = False,
                 threads: int = 1, training: bool = True) -> None:
        super().__init__(CameraSensor(detector), locomotion, num_envs, seed, variant, hold_steps, time_limit,
                         command_low, command_high, weights, collision_ends_episode, threads, training,
                         collision_onsets=False)
        self.detector = detector

    @property
    def cameras(self) -> HeadCameras:
        return self.sensor.cameras

    @property
    def memory(self) -> SearchMemory:
        return self.sensor.memory


# ---- the detector's training frames ----------------------------------------------------------------------
def collect_frames(locomotion: str | Path | nn.Module, num_envs: int, steps: int, seed: int,
                   variant: str = "simplified", time_limit: float = 30.0) -> tuple[Tensor, Tensor]:
    """``(pixels uint8 [N, 48, 64, 3], labels [N, 3])`` with ``N = num_envs x steps``: the head camera at every
    behaviour step of :class:`SearchEnv` episodes (robots seeded ``seed + i``, training seeds) and the
    simulator's ``[visible, bearing, distance]`` of the ball.

    **[choose] The collecting behaviour**: half the robots home on the ball's true bearing (privileged:
    frames of the ball at every distance and bearing in view, walking as the search does) with an
    exploration noise of 0.5 in action units; the other half act uniformly at random (frames without the
    ball, turning and near obstacles)."""
    env = SearchEnv(locomotion, None, num_envs=num_envs, seed=seed, variant=variant, time_limit=time_limit)
    generator = torch.Generator().manual_seed(seed)
    homing = torch.arange(num_envs) % 2 == 0
    td = env.reset()
    frames, labels = [], []
    for _ in range(steps):
        privileged = td["object_privileged"]
        frames.append(td["pixels"].clone())
        bearing = torch.atan2(privileged[:, 1], privileged[:, 0])
        labels.append(torch.stack((privileged[:, 3], bearing, privileged[:, 2]), dim=-1))
        home = torch.tanh(torch.stack((HOMING_SPEED * (torch.cos(bearing) - HOMING_COS), HOMING_YAW * bearing), -1))
        noise = 0.5 * torch.randn((num_envs, 2), generator=generator)
        uniform = 2.0 * torch.rand((num_envs, 2), generator=generator) - 1.0
        td.set("action", torch.where(homing[:, None], (home + noise).clamp(-1.0, 1.0), uniform))
        _, td = env.step_and_maybe_reset(td)
    env.close()
    return torch.cat(frames), torch.cat(labels)


# ---- the evaluation's behaviour ---------------------------------------------------------------------------
class LearnedSearchBehaviour(_ScriptedBehaviour):
    """The trained search actor deciding every :data:`~meped_rl.behaviours.baselines.EVERY` control steps on
    the observation :class:`SearchEnv` builds (:class:`SearchMemory` of the detector's outputs on ``pixels``,
    the range, the actions); reads ``pixels``, ``range``, ``angular_velocity``, ``is_init``; writes
    ``command``. ``seen`` holds the seconds since the detector last saw the ball (the combined
    controller's homing test)."""

    in_keys = ["pixels", "range", "angular_velocity", "is_init"]

    def __init__(self, num_envs: int, actor: BehaviourActor, meta: dict[str, Any],
                 detector: ObjectDetector | None = None) -> None:
        super().__init__(num_envs)
        if meta["hold_steps"] != EVERY:
            raise ValueError(f"the behaviour was trained holding each command {meta['hold_steps']} control steps; "
                             f"the evaluation decides every {EVERY}")
        self.actor = actor
        self.detector = detector if detector is not None else load_detector(meta["detector"])
        self.low, self.high = check_command_box(meta["command_low"], meta["command_high"])
        self.memory = SearchMemory(num_envs)
        self.fresh = np.ones(num_envs, dtype=bool)

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.fresh[rows] = True

    @property
    def seen(self) -> np.ndarray:
        return self.memory.unseen.astype(np.float64)

    def decide(self, tensordict: TensorDictBase) -> None:
        reading = tensordict.get("range").reshape(self.num_envs).numpy()
        vision = self.detector.features(tensordict.get("pixels")).numpy()
        fresh = self.fresh.copy()
        self.memory.push(reading, vision)
        self.memory.restart(fresh, reading, vision)
        self.fresh[:] = False
        obs = TensorDict(self.memory.observation(), batch_size=[self.num_envs])
        obs.set("angular_velocity", tensordict.get("angular_velocity"))
        with torch.no_grad():
            action = self.actor(obs)["action"].clamp(-1.0, 1.0)
        self.memory.act(action.numpy())
        self.command[:] = command_from_action(action, self.low, self.high).double().numpy()
