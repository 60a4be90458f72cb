# The learned object search (recipes/train_search.py): the camera's object detector, then DDPG of
# the search behaviour over the frozen locomotion DNN-CPG. Every knob with its default. Override on the
# command line: section.key=value, e.g.
#   .venv/bin/python recipes/train_search.py run=test collector.total_frames=4800
# Write floats with a dot (1.0e-4). The defaults: a detector stage, then 10 iterations of 8 robots x 300
# behaviour steps (2400 camera frames an iteration). Measured run times: docs/RESULTS.md.

run: default              # outputs go to outputs/<run>/behaviour/search/
seed: 0                   # robot i is seeded seed + i, the detector's frames seed + 700 000 000 + i, the model
                          # selection seed + 500 000 000 + k: all inside meped_rl.envs.seeds.TRAINING_SEEDS
threads: 1                # torch CPU threads (the env steps in the same process)
resume: false             # continue from the newest complete checkpoint under the run's folder (checkpoint/)

env:
  variant: simplified
  arena_family: open      # the layouts (meped_rl.envs.arena): open | occluded (a wall hides the ball in most
                          # layouts; distractors of other colours and shapes)
  num_envs: 8             # robots in one batched env
  seconds: 60.0           # episode time limit (s): 300 behaviour steps = one collector iteration
  hold_steps: 10          # control steps (20 ms) a command is held: 5 Hz, a camera frame at each
  command_low: [0.0, -0.5]    # [v_forward (m/s), yaw_rate (rad/s)] at action -1: what the DNN-CPG tracks
  command_high: [0.1, 0.5]    # ... at action +1
  collision_ends_episode: true   # a contact ends the training episode (meped_rl.behaviours.env)
  reward_weights:         # meped_rl.envs.arena.behaviour_reward, progress = the fall of the ball's distance
    progress: 10.0        # per m the ball's distance falls
    success: 10.0         # at the step within 0.15 m of the ball, facing it
    collision: 5.0        # per behaviour step with a non-foot contact (negated): once, as it ends the episode
    fall: 10.0            # per fall of the locomotion policy (negated)
    proximity: 0.0        # none: the ball itself echoes in the range finder

locomotion:
  checkpoint: outputs/default/calibrate/checkpoint.pt  # the frozen DNN-CPG: the calibrated one (recipes/calibrate.py;
                          # after `make demo`: outputs/demo/calibrate/checkpoint.pt), as in train_behaviour.yaml

detector:
  checkpoint: null        # a detector.pt of an earlier run; null: collect frames and train one (stage 1)
  robots: 16              # robots collecting frames (half homing on the true bearing with noise, half random)
  steps: 250              # behaviour steps each: 4000 training frames
  validation_steps: 60    # on other seeds: 960 frames that measure the detector
  episode_seconds: 20.0   # episode length while collecting (a new layout every 100 frames)
  epochs: 20
  batch_size: 64
  lr: 2.0e-3              # Adam, cosine-annealed to 0 over the epochs
  embedding: 32           # VisionEncoder output (spatial softmax of 32 channels -> 96 -> 32)

learner: ddpg             # ddpg: the search actor below by DDPG | explorer: the exploration network (explorer
                          # section) by supervision from a privileged teacher, no DDPG (recipes/train_search.py)

explorer:
  layouts: 4000           # training layouts of env.arena_family (seeds seed + 800 000 000 + i), range maps by mj_ray
  validation_layouts: 400 # held-out layouts (+ 100 000) measuring its picks
  poses: 4                # the start and up to 3 free places within 1.5 m, per layout (those seeing the ball left out)
  hidden: [128, 128]      # ELU MLP widths: 16 sector ranges -> 16 sector logits
  epochs: 40
  batch_size: 256
  lr: 2.0e-3              # Adam, cosine-annealed to 0 over the epochs
  temperature: 0.25       # m: the teacher's soft choice softmax(-cost / temperature)

actor:
  hidden: [64, 64]        # ELU MLP widths, tanh output
  prior: search           # search: tanh(MLP + the fixed search prior), the MLP's last layer zero at the start
                          # (meped_rl.behaviours.search) | none: tanh(MLP)

critic:
  twin: false             # TD3's twin critics (the smaller target value); false: DDPG's one critic
  mlp_hidden: [256, 256]  # Q = MLP([actor's keys, object_privileged, action])

exploration:
  kind: gaussian          # gaussian | ou
  sigma_init: 0.3         # std in action units ([-1, 1] spans the command box)
  sigma_end: 0.1
  annealing_iterations: 10  # collector iterations from sigma_init to sigma_end
  ou_theta: 0.15

collector:
  total_frames: 24000     # behaviour steps of the whole run (warm-up included): 10 iterations of 8 x 300
  warmup_frames: 2400     # frames before the first update
  warmup_policy: policy   # policy (the prior with noise: the states the search visits) | random

replay_buffer:
  size: 100000

optim:
  batch_size: 256
  utd_ratio: 0.25         # gradient updates per collected frame
  actor_lr: 1.0e-4
  critic_lr: 1.0e-3
  weight_decay: 0.0
  gamma: 0.98             # 50 behaviour steps (10 s) horizon
  tau: 0.005
  max_grad_norm: 10.0
  loss_function: l2
  critic_warmup_updates: 1200   # critic-only updates before the actor learns (two iterations' worth)
  compile: false          # torch.compile the update's losses (its compile time is a large share of this budget)
  bc_weight: 10.0         # x mean squared distance to the prior's actions (recipes/train_search.py); 0: none
  policy_delay: 1         # TD3: the actor and the targets step every policy_delay-th update (1: DDPG)
  target_noise: 0.0       # TD3: std (action units) of the target action's smoothing noise (0.0: DDPG's target)
  noise_clip: 0.2         # TD3: that noise clipped to +-noise_clip

logger:
  eval_every: 3           # collector iterations between deterministic model-selection evaluations
  eval_episodes: 8
  checkpoint_every: 1     # gradient updates between checkpoints (1: after every iteration with updates) and at the end
  progress: true
