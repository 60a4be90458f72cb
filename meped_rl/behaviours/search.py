"""The learned object search (report §3.2.3, §4.4 behaviour 4): the DNN-CPG's convolutional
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
- :class:`ExplorerSearch` (for the ``occluded`` arenas, where the ball hides behind a wall): a scan-and-walk cycle
  whose choice of where to walk next is learned -- :class:`ExplorerNet` reads the range map of the last turn in
  place (the least range per :data:`SECTORS` sector) and picks the sector and the way to turn at the leg's end;
  it is fitted (:func:`train_explorer`) to a privileged teacher's choices on range maps cast by ``mj_ray`` in
  training layouts (:func:`explorer_samples`, :func:`teacher_costs`). Homing is the prior's.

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

import mujoco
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
from meped_rl.envs.arena import (
    BEHAVIOUR_TIME_LIMIT,
    DISTRACTORS,
    OBJECT_RADIUS,
    REWARD_TERMS,
    RewardWeights,
    apply_layout,
    draw_layout,
    footprint_nearest,
    make_arena_physics,
    obstacle_shapes,
    set_arena_family,
)
from meped_rl.envs.command import heading_yaw
from meped_rl.envs.seeds import check_training_seeds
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


def detector_metrics(detector: ObjectDetector, pixels: Tensor, labels: Tensor, batch: int = 512,
                     distractors: Tensor | None = None) -> dict[str, float]:
    """Visibility accuracy and, on frames with the ball visible, the bearing's and distance's mean absolute
    errors (deg, m) of ``detector`` on labelled frames; with ``distractors [N]`` (a distractor in view,
    :func:`collect_frames`) also the frames with a distractor and no ball and the fraction of them the detector
    calls the ball (``distractor_false_positive``)."""
    outs = torch.cat([detector.features(pixels[k:k + batch]) for k in range(0, len(pixels), batch)])
    visible = labels[:, 0] > 0.5
    predicted = outs[:, 0] > 0.5
    both = visible & predicted
    extra = {}
    if distractors is not None:
        lure = distractors.bool() & ~visible
        extra = {"distractor_frames": int(lure.sum()),
                 "distractor_false_positive": float(predicted[lure].float().mean()) if lure.any() else math.nan}
    return extra | {"frames": len(labels), "visible_fraction": float(visible.float().mean()),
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


def close_sighting(vision: Tensor) -> Tensor:
    """``[...]``: whether ``vision [..., HISTORY, 3]`` holds a sighting closer than ``LOST_CLOSE`` m within the last
    ``MEMORY`` s (the ball lost at the bottom of the view: walk straight on)."""
    window = vision[..., -int(round(MEMORY / DECISION_DT)):, :]
    sighted = torch.where(window[..., 0] > 0.5, window[..., 2], torch.full_like(window[..., 2], math.inf))
    return sighted.min(dim=-1).values < LOST_CLOSE


def search_prior(vision: Tensor, unseen: Tensor, reading: Tensor) -> Tensor:
    """The prior's pre-activation ``[..., 2]`` (module docstring) from ``vision [..., HISTORY, 3]``, ``unseen
    [...]`` (s) and the last range ``reading [...]`` (m)."""
    p, bearing = vision[..., -1, 0], vision[..., -1, 1]
    homing = torch.stack((HOMING_SPEED * (torch.cos(bearing) - HOMING_COS), HOMING_YAW * bearing), dim=-1)
    close = close_sighting(vision)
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
    collisions paid per behaviour step in contact, in the search arena ``family``
    (``meped_rl.envs.arena.ARENA_FAMILIES``, or one per robot). The other arguments are ``BehaviourLayerEnv``'s
    (the training seeds checked unless ``training=False``)."""

    def __init__(self, locomotion: str | Path | nn.Module, detector: ObjectDetector | None = None,
                 num_envs: int = 1, seed: int = 0, variant: str = "simplified", hold_steps: int = HOLD_STEPS,
                 time_limit: float = BEHAVIOUR_TIME_LIMIT, command_low: Sequence[float] = COMMAND_LOW,
                 command_high: Sequence[float] = COMMAND_HIGH,
                 weights: RewardWeights | Mapping[str, float] | None = None, collision_ends_episode: bool = False,
                 threads: int = 1, training: bool = True, family: str | Sequence[str] = "open") -> None:
        super().__init__(CameraSensor(detector), locomotion, num_envs, seed, variant, hold_steps, time_limit,
                         command_low, command_high, weights, collision_ends_episode, threads, training,
                         collision_onsets=False)
        set_arena_family(self.inner, family, seed)
        self.detector, self.family = detector, family

    @property
    def cameras(self) -> HeadCameras:
        return self.sensor.cameras

    @property
    def memory(self) -> SearchMemory:
        return self.sensor.memory


# ---- the detector's training frames ----------------------------------------------------------------------
def collect_frames(locomotion: str | Path | nn.Module, num_envs: int, steps: int, seed: int,
                   variant: str = "simplified", time_limit: float = 30.0,
                   family: str = "open") -> tuple[Tensor, Tensor, Tensor]:
    """``(pixels uint8 [N, 48, 64, 3], labels [N, 3], distractors bool [N])`` with ``N = num_envs x steps``: the
    head camera at every behaviour step of :class:`SearchEnv` episodes in the arena ``family`` (robots seeded
    ``seed + i``, training seeds), the simulator's ``[visible, bearing, distance]`` of the ball and whether the
    centre of a distractor (``meped_rl.envs.arena.DISTRACTORS``, active in the ``occluded`` family) is in view.

    **[choose] The collecting behaviour**: half the robots home on the ball's true bearing (privileged:
    frames of the ball at every distance and bearing in view, walking as the search does) with an
    exploration noise of 0.5 in action units; the other half act uniformly at random (frames without the
    ball, turning and near obstacles). **[choose]** The homing half walks ``open`` layouts whatever ``family``:
    behind an ``occluded`` family's wall the true bearing leads into the wall, and the held-out recall of a
    detector fitted on ``occluded`` frames alone was 0.27 (74 frames with the ball of 960); the random half walks
    ``family``'s layouts (its walls and distractors)."""
    homing = torch.arange(num_envs) % 2 == 0
    families = ["open" if home else family for home in homing.tolist()]
    env = SearchEnv(locomotion, None, num_envs=num_envs, seed=seed, variant=variant, time_limit=time_limit,
                    family=families)
    generator = torch.Generator().manual_seed(seed)
    td = env.reset()
    frames, labels, lures = [], [], []
    for _ in range(steps):
        privileged = td["object_privileged"]
        frames.append(td["pixels"].clone())
        seen = [env.cameras.project(f"{name}_geom")[:, 0] for name in DISTRACTORS] if family == "occluded" else []
        lures.append(torch.as_tensor(np.any(seen, axis=0) if seen else np.zeros(num_envs, dtype=bool)))
        bearing = torch.atan2(privileged[:, 1], privileged[:, 0])
        labels.append(torch.stack((privileged[:, 3], bearing, privileged[:, 2]), dim=-1))
        home = torch.tanh(torch.stack((HOMING_SPEED * (torch.cos(bearing) - HOMING_COS), HOMING_YAW * bearing), -1))
        noise = 0.5 * torch.randn((num_envs, 2), generator=generator)
        uniform = 2.0 * torch.rand((num_envs, 2), generator=generator) - 1.0
        td.set("action", torch.where(homing[:, None], (home + noise).clamp(-1.0, 1.0), uniform))
        _, td = env.step_and_maybe_reset(td)
    env.close()
    return torch.cat(frames), torch.cat(labels), torch.cat(lures).bool()


# ---- the evaluation's behaviour ---------------------------------------------------------------------------
class _DetectorSearch(_ScriptedBehaviour):
    """What the camera searches share: the detector (``meta["detector"]``'s unless given), the command box of
    ``meta``, the :class:`SearchMemory` of the detector's outputs, and its restart at each robot's new episode."""

    def __init__(self, num_envs: int, meta: dict[str, Any], detector: ObjectDetector | None = None) -> None:
        super().__init__(num_envs)
        if meta["hold_steps"] != EVERY:
            raise ValueError(f"the behaviour was trained holding each command {meta['hold_steps']} control steps; "
                             f"the evaluation decides every {EVERY}")
        self.detector = detector if detector is not None else load_detector(meta["detector"])
        self.low, self.high = check_command_box(meta["command_low"], meta["command_high"])
        self.memory = SearchMemory(num_envs)
        self.fresh = np.ones(num_envs, dtype=bool)

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.fresh[rows] = True

    def _sense(self, tensordict: TensorDictBase) -> tuple[np.ndarray, np.ndarray]:
        """(the range ``[n]``, which robots' episodes just started ``[n]``) of this decision, once the range and
        the detector's outputs on ``pixels`` are in the memory (restarted for those robots)."""
        reading = tensordict.get("range").reshape(self.num_envs).numpy()
        vision = self.detector.features(tensordict.get("pixels")).numpy()
        fresh = self.fresh.copy()
        self.memory.push(reading, vision)
        self.memory.restart(fresh, reading, vision)
        self.fresh[:] = False
        return reading, fresh


class LearnedSearchBehaviour(_DetectorSearch):
    """The trained search actor deciding every :data:`~meped_rl.behaviours.baselines.EVERY` control steps on
    the observation :class:`SearchEnv` builds (:class:`SearchMemory` of the detector's outputs on ``pixels``,
    the range, the actions); reads ``pixels``, ``range``, ``angular_velocity``, ``is_init``; writes
    ``command``. ``seen`` holds the seconds since the detector last saw the ball (the combined
    controller's homing test)."""

    in_keys = ["pixels", "range", "angular_velocity", "is_init"]

    def __init__(self, num_envs: int, actor: BehaviourActor, meta: dict[str, Any],
                 detector: ObjectDetector | None = None) -> None:
        super().__init__(num_envs, meta, detector)
        self.actor = actor

    @property
    def seen(self) -> np.ndarray:
        return self.memory.unseen.astype(np.float64)

    def decide(self, tensordict: TensorDictBase) -> None:
        self._sense(tensordict)
        obs = TensorDict(self.memory.observation(), batch_size=[self.num_envs])
        obs.set("angular_velocity", tensordict.get("angular_velocity"))
        with torch.no_grad():
            action = self.actor(obs)["action"].clamp(-1.0, 1.0)
        self.memory.act(action.numpy())
        self.command[:] = command_from_action(action, self.low, self.high).double().numpy()


# ---- the learned exploration: where to look next -------------------------------------------------------
#: The explorer's range map: sectors of a full turn, each the least range read while the heading was in it.
SECTORS = 16
SECTOR = 2.0 * math.pi / SECTORS  # rad
RANGE_CAP = 4.5  # m, the range finder's clamp (``meped_rl.envs.physics``)
# m: the walk's longest leg, its stop distance ahead, the least leg; the lateral half-width its path must clear
WALK_MAX, WALK_STOP, WALK_MIN, WALK_HALF_WIDTH = 1.2, 0.35, 0.3, 0.1
TURN_DONE = 0.15  # rad: a turn toward the chosen heading ends within this
REHOME = 2.0  # s: a ball lost after homing this long starts a new cycle (a shorter sighting resumes the old one)
EXPLORER_FORMAT_KIND = "ExplorerNet"
SENSOR_HEIGHT, CAMERA_HEIGHT, CAMERA_AHEAD = 0.105, 0.115, 0.064  # m, at the start pose (the MJCF's sites)
# the teacher's cost (m of walking): per rad turned (0.5 rad/s against 0.1 m/s), and a leg that never sees the ball
TURN_COST, UNSEEN_COST = 0.2, 1.5
SCAN, TURN_TO, GO = 0, 1, 2


class ExplorerNet(nn.Module):
    """``forward(ranges [..., SECTORS]) -> [..., 2 SECTORS]``: the logits of which sector of the range map to walk
    into (sector ``j`` at ``j x SECTOR`` rad left of the current heading), then per sector the logit that the
    ball will lie to the right at the leg's end (the way the next scan turns), from the map's ranges (m;
    entering as ``range / RANGE_CAP``), trained on the privileged teacher's choices (:func:`explorer_samples`)."""

    def __init__(self, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden widths must be >= 1, got {list(hidden)}")
        self.hidden = [int(h) for h in hidden]
        self.net = mlp(SECTORS, self.hidden, 2 * SECTORS)

    def forward(self, ranges: Tensor) -> Tensor:
        if ranges.shape[-1] != SECTORS:
            raise ValueError(f"ExplorerNet reads {SECTORS} sector ranges, got {ranges.shape[-1]}")
        return self.net(ranges.clamp(0.0, RANGE_CAP) / RANGE_CAP)


def _ray(model: Any, data: Any, origin: np.ndarray, direction: np.ndarray) -> tuple[float, int]:
    """``mj_ray`` from ``origin`` along ``direction`` over every geom: (distance or -1, geom id or -1)."""
    hit = np.zeros(1, dtype=np.int32)
    distance = mujoco.mj_ray(model, data, origin, direction, None, 1, -1, hit)
    return float(distance), int(hit[0])


def sector_ranges(model: Any, data: Any, xy: np.ndarray, yaw: float) -> np.ndarray:
    """``[SECTORS]``: the range map a full turn in place at ``xy`` would read, relative to heading ``yaw`` (sector
    ``j`` the least of four horizontal range-finder rays across ``[j - 1/2, j + 1/2] x SECTOR``, clamped to
    ``RANGE_CAP``), on an arena model whose robot is out of the way."""
    out = np.full(SECTORS, RANGE_CAP)
    for j in range(SECTORS):
        for offset in (-0.375, -0.125, 0.125, 0.375):
            h = yaw + (j + offset) * SECTOR
            d = np.array([math.cos(h), math.sin(h), 0.0])
            origin = np.array([xy[0], xy[1], SENSOR_HEIGHT]) + 0.062 * d
            r, _ = _ray(model, data, origin, d)
            if r >= 0.0:
                out[j] = min(out[j], r)
    return out


def ball_visible(model: Any, data: Any, xy: np.ndarray, ball: np.ndarray, ball_geom: int) -> bool:
    """Whether the head camera of a robot at ``xy`` turned toward the ball at ``ball`` (xyz) sees its centre."""
    delta = ball[:2] - xy
    heading = delta / max(float(np.hypot(*delta)), 1e-9)
    origin = np.array([*(xy + CAMERA_AHEAD * heading), CAMERA_HEIGHT])
    _, geom = _ray(model, data, origin, ball - origin)
    return geom == ball_geom


def teacher_costs(model: Any, data: Any, xy: np.ndarray, yaw: float, ball: np.ndarray, ball_geom: int,
                  ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(costs [SECTORS], right [SECTORS])``: the privileged teacher's cost (m) of walking into each sector from
    ``xy`` at ``yaw``: the turn (``TURN_COST`` per rad), then a straight leg (up to ``WALK_MAX``, ending
    ``WALK_STOP`` before what the sector's range and two rays ``WALK_HALF_WIDTH`` beside the path meet) walked
    until the camera sees the ball, plus the straight line from there to the ball; a leg that never sees it
    costs ``UNSEEN_COST`` more. ``right``: 1 where the ball lies to the right of the leg's heading from where the
    leg ends (where it first sees the ball, or its end), 0 to the left: the way to turn to look for it."""
    costs, right = np.zeros(SECTORS), np.zeros(SECTORS)
    for j in range(SECTORS):
        angle = j * SECTOR
        turn = abs(math.remainder(angle, 2.0 * math.pi))
        h = yaw + angle
        d = np.array([math.cos(h), math.sin(h)])
        side = np.array([-d[1], d[0]])
        free = ranges[j]
        for lateral in (-WALK_HALF_WIDTH, WALK_HALF_WIDTH):
            origin = np.array([*(xy + lateral * side), SENSOR_HEIGHT])
            r, _ = _ray(model, data, origin, np.array([*d, 0.0]))
            if r >= 0.0:
                free = min(free, r)
        leg = float(np.clip(free - WALK_STOP, 0.0, WALK_MAX))
        cost, end = None, xy + leg * d
        for s in np.arange(0.0, leg + 1e-9, 0.1):
            p = xy + s * d
            if ball_visible(model, data, p, ball, ball_geom):
                cost, end = s + float(np.hypot(*(ball[:2] - p))), p
                break
        if cost is None:
            cost = leg + UNSEEN_COST + float(np.hypot(*(ball[:2] - end)))
        costs[j] = TURN_COST * turn + cost
        delta = ball[:2] - end
        right[j] = float(d[0] * delta[1] - d[1] * delta[0] < 0.0)
    return costs, right


#: The explorer's training layouts: ``seed + EXPLORER_SEEDS + i`` (training seeds, apart from the robots', the
#: model selection's and the detector's).
EXPLORER_SEEDS = 800_000_000


def explorer_samples(layouts: int, seed: int, family: str = "occluded", poses: int = 4,
                     variant: str = "simplified") -> tuple[Tensor, Tensor, Tensor]:
    """``(ranges [N, SECTORS], costs [N, SECTORS], right [N, SECTORS])``: range maps, the teacher's sector costs
    and turning sides (:func:`sector_ranges`, :func:`teacher_costs`) at up to ``poses`` poses of each of
    ``layouts`` search layouts of ``family`` (layout ``i`` drawn from seed ``seed + EXPLORER_SEEDS + i``, training
    seeds): the start (the heading after the first turn in place: 0 +- 0.2 rad) and random free places within
    1.5 m of it (0.25 m from every obstacle, any heading); poses that see the ball are left out (the search homes
    there)."""
    check_training_seeds(seed + EXPLORER_SEEDS, layouts)
    model = make_arena_physics(variant).model.ptr
    data = mujoco.MjData(model)
    data.qpos[0:3] = (-50.0, -50.0, 0.1)  # the robot out of every ray's way
    ball_geom = model.geom("object").id
    maps, costs, sides = [], [], []
    for i in range(layouts):
        random = np.random.RandomState(seed + EXPLORER_SEEDS + i)
        layout = draw_layout("search", random, family)
        apply_layout(model, layout)
        mujoco.mj_kinematics(model, data)
        ball = np.array([*layout.target, OBJECT_RADIUS])
        shapes = list(obstacle_shapes(layout).values())
        for k in range(poses):
            if k == 0:
                xy, yaw = np.zeros(2), random.normal(0.0, 0.2)
            else:
                for _ in range(50):
                    xy = random.uniform(-1.5, 1.5, size=2)
                    if np.hypot(*xy) <= 1.5 and all(np.hypot(*(footprint_nearest(s, xy) - xy)) > 0.25 for s in shapes):
                        break
                else:
                    continue
                yaw = random.uniform(-math.pi, math.pi)
            if ball_visible(model, data, xy, ball, ball_geom):
                continue
            ranges = sector_ranges(model, data, xy, yaw)
            cost, right = teacher_costs(model, data, xy, yaw, ball, ball_geom, ranges)
            maps.append(ranges)
            costs.append(cost)
            sides.append(right)
    return tuple(torch.as_tensor(np.array(x), dtype=torch.float32) for x in (maps, costs, sides))


def mirror_sectors(x: Tensor) -> Tensor:
    """``[..., SECTORS]`` seen in a mirror about the heading: sector ``j`` -> ``-j``."""
    return torch.roll(torch.flip(x, dims=(-1,)), 1, dims=-1)


def train_explorer(ranges: Tensor, costs: Tensor, right: Tensor, hidden: Sequence[int] = (64, 64), epochs: int = 200,
                   batch_size: int = 256, lr: float = 2e-3, temperature: float = 0.25,
                   seed: int = 0) -> tuple[ExplorerNet, list[float]]:
    """A fresh :class:`ExplorerNet` fitted by Adam (cosine-annealed) to the teacher's soft choice
    ``q = softmax(-costs / temperature)`` by cross-entropy, and to its sides ``right`` by binary cross-entropy
    weighted by ``q``, on the samples and their mirror images; seeded. Returns it in eval mode and each epoch's
    mean loss."""
    if ranges.ndim != 2 or ranges.shape[-1] != SECTORS or costs.shape != ranges.shape or right.shape != ranges.shape:
        raise ValueError(f"need ranges, costs and right [N, {SECTORS}], got {list(ranges.shape)}, "
                         f"{list(costs.shape)}, {list(right.shape)}")
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    x = torch.cat((ranges, mirror_sectors(ranges)))
    target = torch.softmax(-torch.cat((costs, mirror_sectors(costs))) / temperature, dim=-1)
    sides = torch.cat((right, 1.0 - mirror_sectors(right)))
    net = ExplorerNet(hidden)
    optimiser = torch.optim.Adam(net.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, epochs)
    history = []
    for _ in range(epochs):
        order = torch.randperm(len(x), generator=generator)
        losses = []
        for k in range(0, len(order), batch_size):
            rows = order[k:k + batch_size]
            out = net(x[rows])
            pick, side = out[:, :SECTORS], out[:, SECTORS:]
            bce = nn.functional.binary_cross_entropy_with_logits(side, sides[rows], reduction="none")
            loss = (-(target[rows] * torch.log_softmax(pick, dim=-1)) + target[rows] * bce).sum(-1).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        schedule.step()
        history.append(float(np.mean(losses)))
    net.eval()
    return net, history


def explorer_metrics(net: ExplorerNet | None, ranges: Tensor, costs: Tensor, right: Tensor) -> dict[str, float]:
    """On held-out samples: the mean teacher cost (m) of the sector ``net`` picks (``None``: the sector with the
    longest range, the unlearned rule), against the best sector's and a uniformly random one's; how often the
    pick is the best, and how often the side it would turn at the leg's end is the teacher's (``None``: left)."""
    with torch.no_grad():
        out = net(ranges) if net is not None else torch.cat((ranges, torch.full_like(ranges, -1.0)), -1)
    pick = out[:, :SECTORS].argmax(-1)
    chosen = costs.gather(-1, pick[:, None])[:, 0]
    side = out[:, SECTORS:].gather(-1, pick[:, None])[:, 0] > 0.0
    best = costs.min(-1).values
    return {"samples": len(costs), "chosen_cost_m": float(chosen.mean()), "best_cost_m": float(best.mean()),
            "random_cost_m": float(costs.mean()),
            "best_pick_fraction": float((chosen <= best + 1e-6).float().mean()),
            "side_accuracy": float((side == (right.gather(-1, pick[:, None])[:, 0] > 0.5)).float().mean())}


def save_explorer(path: str | Path, net: ExplorerNet, detector: str | Path, hold_steps: int,
                  command_low: Sequence[float], command_high: Sequence[float], locomotion: str,
                  metrics: dict[str, Any] | None = None) -> Path:
    """Write the explorer network and what it runs with (:func:`load_explorer`) in the weights format
    (``meped_rl.modules.weights.save_weights``: kind "ExplorerNet", config ``hidden``; beside it the detector's
    checkpoint path, hold steps, command box, locomotion checkpoint path), atomically."""
    meta = behaviour_meta(hold_steps, command_low, command_high, locomotion, metrics)
    return save_weights(path, net, EXPLORER_FORMAT_KIND, {"hidden": net.hidden}, metrics=meta.pop("metrics"),
                        extra={"detector": str(detector), **meta})


def load_explorer(path: str | Path) -> tuple[ExplorerNet, dict[str, Any]]:
    """The explorer saved at ``path`` (:func:`save_explorer`), in eval mode, and its metadata (``detector`` and
    those of ``meped_rl.behaviours.policy.read_behaviour_meta``); ``FileNotFoundError`` for a missing file,
    ``ValueError`` naming the file and the entry for anything ``meped_rl.modules.weights.load`` refuses or a
    missing or mistyped entry."""
    net, payload = load(path, lambda c: ExplorerNet(c["hidden"]), EXPLORER_FORMAT_KIND, "search explorer",
                        spec={"hidden": "sizes"})
    meta = {"detector": entry(payload, path, "detector", str), **read_behaviour_meta(payload, path)}
    net.eval()
    net.requires_grad_(False)
    return net, meta


class ExplorerSearch(_DetectorSearch):
    """The search with learned exploration, deciding every :data:`~meped_rl.behaviours.baselines.EVERY` control
    steps; reads ``pixels``, ``range``, ``orientation`` (the IMU's, for the heading), ``is_init``; writes
    ``command``.

    While the detector sees the ball, or within ``MEMORY`` s of a close-up sighting, it homes as the search prior
    does (:func:`search_prior`). Otherwise it runs a cycle: **scan** -- turn in place (left) one revolution and a
    half sector, keeping per sector of the heading the least range read (the range map, :data:`SECTORS`
    sectors); **choose** -- ``net`` (an :class:`ExplorerNet`) picks a sector of the map, relative to the
    heading; ``net=None`` picks the sector with the longest range (the same cycle, nothing learned);
    **turn** toward it; **go** straight along it (holding the heading) for the map's range less ``WALK_STOP``
    (``WALK_MIN`` .. ``WALK_MAX`` m, by the commanded speed) or until the range reads below ``WALK_STOP``; then
    scan again, turning the way ``net`` expects the ball (its side logit of the sector; left without ``net``).
    A ball lost after ``REHOME`` s of homing starts a new cycle; a shorter sighting (a far ball seen in one
    frame, a false detection) resumes the cycle where it was. ``meta``: the checkpoint's (command box, hold
    steps)."""

    in_keys = ["pixels", "range", "orientation", "is_init"]

    def __init__(self, num_envs: int, net: ExplorerNet | None, meta: dict[str, Any],
                 detector: ObjectDetector | None = None) -> None:
        super().__init__(num_envs, meta, detector)
        self.net = net
        self.mode = np.full(num_envs, SCAN)
        self.turned, self.last_yaw, self.reference = np.zeros(num_envs), np.zeros(num_envs), np.zeros(num_envs)
        self.map = np.full((num_envs, SECTORS), RANGE_CAP)
        self.target, self.leg, self.walked = np.zeros(num_envs), np.zeros(num_envs), np.zeros(num_envs)
        self.homing, self.homed = np.zeros(num_envs, dtype=bool), np.zeros(num_envs)
        self.direction, self.next_direction = np.ones(num_envs), np.ones(num_envs)  # +1 left, -1 right

    def _scan(self, rows: np.ndarray, yaw: np.ndarray, direction: np.ndarray) -> None:
        """Robots ``rows`` (a mask) start a scan at heading ``yaw``, turning ``direction`` (+1 left, -1 right)."""
        self.mode[rows], self.turned[rows], self.reference[rows] = SCAN, 0.0, yaw[rows]
        self.direction[rows] = direction[rows]
        self.map[rows] = RANGE_CAP

    def _choose(self, rows: np.ndarray, yaw: np.ndarray) -> None:
        """Robots ``rows`` (indices) pick their sector from the map (class docstring) and start turning to it."""
        current = np.round(np.remainder(yaw[rows] - self.reference[rows], 2 * math.pi) / SECTOR).astype(int)
        relative = self.map[rows[:, None], (current[:, None] + np.arange(SECTORS)) % SECTORS]
        if self.net is not None:
            with torch.no_grad():
                out = self.net(torch.as_tensor(relative, dtype=torch.float32)).numpy()
            pick = out[:, :SECTORS].argmax(-1)
            self.next_direction[rows] = np.where(out[np.arange(len(rows)), SECTORS + pick] > 0.0, -1.0, 1.0)
        else:
            pick = relative.argmax(-1)
            self.next_direction[rows] = 1.0
        self.target[rows] = self.reference[rows] + (current + pick) * SECTOR
        self.leg[rows] = np.clip(relative[np.arange(len(rows)), pick] - WALK_STOP, WALK_MIN, WALK_MAX)
        self.mode[rows] = TURN_TO

    def decide(self, tensordict: TensorDictBase) -> None:
        n = self.num_envs
        reading, fresh = self._sense(tensordict)
        yaw = heading_yaw(tensordict.get("orientation").double().numpy()).reshape(n)
        history = torch.from_numpy(self.memory.vision)
        homing = ((history[:, -1, 0] > 0.5) | close_sighting(history)).numpy()
        lost = self.homing & ~homing & (self.homed >= REHOME)
        self._scan(fresh | lost, yaw, np.ones(n))  # a new episode, or a ball lost after homing on it: a new cycle
        self.homed = np.where(homing & ~fresh, self.homed + DECISION_DT, 0.0)
        self.last_yaw[fresh] = yaw[fresh]
        self.homing = homing
        action = np.zeros((n, 2))
        scanning = (self.mode == SCAN) & ~homing
        step = np.remainder(yaw - self.last_yaw + math.pi, 2 * math.pi) - math.pi
        self.turned[scanning] += (self.direction * step)[scanning]
        sector = np.round(np.remainder(yaw - self.reference, 2 * math.pi) / SECTOR).astype(int) % SECTORS
        rows = np.flatnonzero(scanning)
        self.map[rows, sector[rows]] = np.minimum(self.map[rows, sector[rows]], reading[rows])
        action[scanning] = np.stack((-np.ones(n), self.direction), -1)[scanning]
        done = np.flatnonzero(scanning & (self.turned >= 2 * math.pi + SECTOR / 2))
        if len(done):
            self._choose(done, yaw)
        error = np.remainder(self.target - yaw + math.pi, 2 * math.pi) - math.pi
        turning = (self.mode == TURN_TO) & ~homing
        arrived = turning & (np.abs(error) < TURN_DONE)
        self.mode[arrived], self.walked[arrived] = GO, 0.0
        action[turning & ~arrived] = np.stack((-np.ones(n), np.clip(3.0 * error, -1.0, 1.0)), -1)[turning & ~arrived]
        going = (self.mode == GO) & ~homing
        stop = going & ((self.walked >= self.leg) | (reading < WALK_STOP))
        self._scan(stop, yaw, self.next_direction)
        going &= ~stop
        action[going] = np.stack((np.ones(n), np.clip(2.0 * error, -1.0, 1.0)), -1)[going]
        self.walked[going] += float(self.high[0]) * DECISION_DT
        action[stop] = np.stack((-np.ones(n), self.direction), -1)[stop]
        if homing.any():
            pre = search_prior(history[homing], torch.zeros(int(homing.sum())), torch.full((int(homing.sum()),), 4.5))
            action[homing] = torch.tanh(pre).numpy()
        self.last_yaw[:] = yaw
        self.memory.act(action.astype(np.float32))
        self.command[:] = command_from_action(torch.as_tensor(action, dtype=torch.float32), self.low,
                                              self.high).double().numpy()
