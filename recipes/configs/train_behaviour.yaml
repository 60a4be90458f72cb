# DDPG training of the obstacle behaviour over the frozen locomotion DNN-CPG (recipes/train_behaviour.py).
# Every knob with its default. Override on the command line: section.key=value, e.g.
#   .venv/bin/python recipes/train_behaviour.py run=test collector.total_frames=4800
# Write floats with a dot (1.0e-4). The defaults: 20 iterations of 8 x 300 behaviour steps (24 000 control
# steps of the DNN-CPG) and 1200 updates each. Measured run times: docs/RESULTS.md.

run: default              # outputs go to outputs/<run>/behaviour/<behaviour>/
behaviour: obstacles      # obstacles (the MLP on range + beacon); the search: recipes/train_search.py
seed: 0                   # robot i is seeded seed + i, the model-selection episodes seed + 500 000 000 + k:
                          # both inside meped_rl.envs.seeds.TRAINING_SEEDS (the evaluation's seeds stay unseen)
threads: 1                # torch CPU threads (the env steps in the same process)
resume: false             # continue from the newest complete checkpoint under the run's folder (checkpoint/)

env:
  variant: simplified
  num_envs: 8             # robots in one batched env
  seconds: 60.0           # episode time limit (s): 300 behaviour steps = one collector iteration
  hold_steps: 10          # control steps (20 ms) a command is held: 5 Hz (meped_rl.behaviours.env)
  command_low: [0.0, -0.5]    # [v_forward (m/s), yaw_rate (rad/s)] at action -1: what the DNN-CPG tracks
  command_high: [0.1, 0.5]    # ... at action +1
  collision_ends_episode: true   # a contact ends the training episode (meped_rl.behaviours.env) ...
  contact_curriculum: 0.5        # ... until this fraction of total_frames; then episodes run on after contacts
  reward_weights:         # meped_rl.envs.arena.behaviour_reward
    progress: 10.0        # per m the goal distance falls
    success: 10.0         # at the step that reaches the goal
    collision: 5.0        # per counted collision (a non-foot contact after 0.5 s clear; negated)
    fall: 10.0            # per fall of the locomotion policy (negated)
    proximity: 0.5        # x max(0, 1 - range / 0.3 m) per behaviour step (negated)
    clearance: 0.5        # x clip((0.3 m - c) / 0.2 m, 0, 1), c the nearest obstacle's clearance (negated)

locomotion:
  checkpoint: outputs/default/calibrate/checkpoint.pt  # the frozen DNN-CPG: the calibrated one (recipes/calibrate.py),
                          # or pretrain/checkpoint.pt, ddpg/actor_*.pt

actor:
  hidden: [64, 64]        # ELU MLP widths, tanh output
  prior: homing           # homing: tanh(MLP + fixed beacon-homing term), the MLP's last layer zero at the start
                          # (meped_rl.behaviours.policy) | none: tanh(MLP)
  inputs: echo_memory     # echo_memory: + the dead-reckoned echoes (meped_rl.behaviours.env.EchoMemory) |
                          # history: range and action history, beacon, gyro only (checkpoints without the echo memory)

critic:
  twin: false             # TD3's twin critics (the smaller target value); false: DDPG's one critic
  mlp_hidden: [256, 256]  # Q = MLP([actor's keys, action])

exploration:
  kind: gaussian          # gaussian | ou (its dt is the control step's: far slower than a behaviour step)
  sigma_init: 0.4         # std in action units ([-1, 1] spans the command box)
  sigma_end: 0.1
  annealing_iterations: 20  # collector iterations from sigma_init to sigma_end
  ou_theta: 0.15

collector:
  total_frames: 48000     # behaviour steps of the whole run (warm-up included): 20 iterations of 8 x 300
  warmup_frames: 4800     # frames before the first update
  warmup_policy: random   # random (uniform commands) | policy

replay_buffer:
  size: 300000

optim:
  batch_size: 256
  utd_ratio: 0.5          # gradient updates per collected frame
  actor_lr: 3.0e-4
  critic_lr: 1.0e-3
  weight_decay: 0.0
  gamma: 0.98             # 50 behaviour steps (10 s) horizon: a detour round an obstacle
  tau: 0.005
  max_grad_norm: 10.0
  loss_function: l2
  critic_warmup_updates: 1000   # critic-only updates before the actor learns
  compile: true           # torch.compile the update's losses (meped_rl.training.ddpg.update): same numbers, faster
  bc_weight: 0.0          # x mean squared distance to the initial actor's actions; 0: none
  policy_delay: 1         # TD3: the actor and the targets step every policy_delay-th update (1: DDPG)
  target_noise: 0.0       # TD3: std (action units) of the target action's smoothing noise (0.0: DDPG's target)
  noise_clip: 0.2         # TD3: that noise clipped to +-noise_clip

logger:
  eval_every: 5           # collector iterations between deterministic model-selection evaluations
  eval_episodes: 8
  checkpoint_every: 1     # gradient updates between checkpoints (1: after every iteration with updates) and at the end
  progress: false
