"""The seed policy: which seeds training, model selection, the detector's frames and evaluation draw.

Every env robot's RNG (terrain, domain randomisation, arena layouts, commands) comes from its integer seed, so
what a run may see is fixed by the seeds it uses. The seeds ``0 .. 2**32 - 2`` are split in two ranges that never
meet:

- :data:`TRAINING_SEEDS` ``[0, 10^9)``: everything a training run draws. A run's ``seed`` (at most
  :data:`MAX_RUN_SEED`, the bound of the training recipes' ``seed`` key) is the start of three parts that lie
  one after the other inside it:

  - :data:`ROBOT_SEED_RANGE` ``[0, 5 x 10^8)``: the training robots, ``seed + WORKER_SEED_STRIDE * w + i``
    (robot ``i`` of collector worker ``w``), and the calibration's measuring robots ``seed + k``;
  - :data:`SELECTION_SEED_RANGE` ``[5 x 10^8, 7 x 10^8)``: the model selection's (periodic evaluation's)
    episodes, ``seed + SELECTION_SEEDS + k``, so the actor kept as the best is chosen without looking at an
    evaluation seed;
  - :data:`DETECTOR_SEED_RANGE` ``[7 x 10^8, 10^9)``: the search detector's training frames, ``seed +
    DETECTOR_SEEDS + i``, and its validation frames, ``seed + DETECTOR_SEEDS + DETECTOR_VALIDATION_OFFSET + i``.

- :data:`EVALUATION_SEEDS` ``[10^9, 2**32 - 1)``: the final evaluations, which no training run draws: the
  locomotion grid (``recipes/evaluate.py``, from its ``seed``, ``10^9`` by default), the gait analysis (from
  :data:`GAIT_ANALYSIS_SEED`, half a million seeds above the grid's) and the behaviour layouts
  (``recipes/evaluate_behaviours.py``, ``EVALUATION_SEEDS.start + seed_offset + i``).

The parts do not overlap because each offset lies above the seeds the part before it can reach: with ``seed <=
MAX_RUN_SEED`` (10^8), at most 64 workers and 1024 robots a worker (the DDPG config's bounds), the training robots
stay below 1.001 x 10^8; the behaviour recipes' at most 256 selection episodes below 6.001 x 10^8; the detector's
at most 256 robots, validation included, below 8.001 x 10^8. The behaviour recipes and the calibration call
:func:`check_training_seeds` on every robot range they build, so a seed outside :data:`TRAINING_SEEDS` fails at
start-up instead of training on an evaluation seed.
"""

from __future__ import annotations

from meped_rl.envs.config import is_integer

#: The seeds training draws from (robots, model selection, the detector's frames).
TRAINING_SEEDS = range(0, 1_000_000_000)
#: The seeds only the final evaluations use; disjoint from :data:`TRAINING_SEEDS`.
EVALUATION_SEEDS = range(1_000_000_000, 2**32 - 1)

#: The largest ``seed`` a training recipe accepts (its config's bound): the start of a run's training robots.
MAX_RUN_SEED = 100_000_000
#: Seed stride between collector workers: robot ``i`` of worker ``w`` is seeded ``seed + 1000 w + i``.
WORKER_SEED_STRIDE = 1000
#: Offset of the model selection's episodes: episode ``k`` is seeded ``seed + SELECTION_SEEDS + k``.
SELECTION_SEEDS = 500_000_000
#: Offset of the search detector's training frames: robot ``i`` is seeded ``seed + DETECTOR_SEEDS + i``.
DETECTOR_SEEDS = 700_000_000
#: Offset of the detector's validation frames from its training frames (``seed + DETECTOR_SEEDS + 1000 + i``).
DETECTOR_VALIDATION_OFFSET = 1000
#: The gait analysis's first robot seed (``recipes/analyse_gaits.py``): evaluation seeds, apart from the grid's.
GAIT_ANALYSIS_SEED = 1_000_500_000

#: The parts of :data:`TRAINING_SEEDS`, by use (module docstring).
ROBOT_SEED_RANGE = range(TRAINING_SEEDS.start, SELECTION_SEEDS)
SELECTION_SEED_RANGE = range(SELECTION_SEEDS, DETECTOR_SEEDS)
DETECTOR_SEED_RANGE = range(DETECTOR_SEEDS, TRAINING_SEEDS.stop)


def check_training_seeds(seed: int, num_envs: int) -> None:
    """``ValueError`` unless ``seed`` is an integer, ``num_envs`` an integer >= 1 (bools refused, numpy integers
    accepted) and robots ``seed .. seed + num_envs - 1`` all lie in :data:`TRAINING_SEEDS` (a training run calls
    it on every robot range it builds, so it never draws an evaluation seed's RNG)."""
    if not is_integer(num_envs) or num_envs < 1:
        raise ValueError(f"the number of training robots must be an integer >= 1, got {num_envs!r}")
    if not is_integer(seed):
        raise ValueError(f"training seed must be an integer in [{TRAINING_SEEDS.start}, {TRAINING_SEEDS.stop - 1}], "
                         f"got {seed!r} ({type(seed).__name__})")
    seed, num_envs = int(seed), int(num_envs)
    if not (TRAINING_SEEDS.start <= seed and seed + num_envs <= TRAINING_SEEDS.stop):
        raise ValueError(f"training seeds {seed} .. {seed + num_envs - 1} leave TRAINING_SEEDS "
                         f"[{TRAINING_SEEDS.start}, {TRAINING_SEEDS.stop}): seeds from {EVALUATION_SEEDS.start} "
                         "on are kept for evaluation")
