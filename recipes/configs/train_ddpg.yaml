# DDPG fine-tuning of the DNN-CPG in the MePed simulation (SPEC §6, report ch. 5).
# Every knob with its default. Override on the command line: section.key=value, e.g.
#   .venv/bin/python recipes/train_ddpg.py run=test collector.total_frames=20000 critic.kind=mlp
# Write floats with a dot (1.0e-4): plain YAML reads 1e-4 as a string.
# The defaults: 60 iterations of 8 robots x 4 s; `make demo` runs the first 10 (recipes/demo.py).
# Measured run times and the DDPG / TD3 comparison: docs/RESULTS.md.

run: default              # outputs go to outputs/<run>/ddpg/
seed: 0
threads: 1                # torch CPU threads (the env steps in the same process)
resume: false             # continue from outputs/<run>/ddpg/checkpoint

env:
  task: walk              # walk | rough
  variant: simplified     # simplified | meped
  num_envs: 8             # robots in one batched env
  episode_steps: 200      # control steps (4 s) per episode = per collector iteration
  reward: locomotion      # locomotion (ZMP stability + COT + tracking) | task (the env's own [0, 1])
  reward_weights:         # reward = sum of weight x term (locomotion only)
    stability: 10.0       # M_stability (m), eq. 4.29
    energy: 0.01          # -COT, eq. 4.37
    velocity: 0.0         # exp(-|v - v_d|^2 / 0.025^2) of the instant base velocity
    task: 0.0             # the task's tolerance reward on the instant velocity
    mean_velocity: 4.0    # exp(-|v_bar - v_d|^2 / sigma^2), v_bar the gait-averaged velocity (env.mean_velocity)
    gait_cot: 0.0         # -P / (m g v_bar_fwd): eq. 4.37 over the gait-averaged speed
    yaw_rate: 2.0         # exp(-(w_bar - w_d)^2 / yaw_rate_sigma^2), w_bar the gait-averaged yaw rate
  mean_velocity:
    sigma: 0.02           # m/s: 20 % of 0.1 m/s -> exp(-1)
    time_constant: 0.6    # s, about one gait period
    band: 0.1             # fraction of the command scored 1 (flat top, as dm-control's tolerance); 0: Gaussian
    yaw_rate_sigma: 0.1   # rad/s: 25 % of 0.4 rad/s -> exp(-1)
  speed_range: [0.0, 0.235]   # m/s, commanded forward speeds of the training episodes: standing still to the
                              # fastest trot of the gait library (meped_rl.envs.command)
  yaw_rate_range: [-0.5, 0.5] # rad/s; each episode's command changes every 2-4 s with 0.5 s ramps
  init_joint_noise: 0.1   # rad
  randomization:          # domain randomisation, drawn per episode from each robot's seeded RNG
    enabled: true
    friction: [0.5, 1.25]         # x the nominal sliding friction (all geoms, one factor an episode)
    mass_scale: [0.8, 1.2]        # x each body's mass and inertia (independently per body)
    payload: [0.0, 0.5]           # a load of up to +50 % of the robot's mass on the base
    servo_gain_scale: [0.8, 1.2]  # x each servo's position gain (kp and its bias, per servo)
    action_delay: [1, 2]          # control steps of 20 ms: 20-40 ms between the action and the servo

actor:
  init: pretrained        # pretrained | scratch
  checkpoint: outputs/default/calibrate/checkpoint.pt   # recipes/calibrate.py's (or pretrain/checkpoint.pt)
  horizon: 8              # lookahead actions ("cpg", "lookahead"): the stability reward's next support line
                          # through FK (8 x 20 ms = one swing at T = 0.6 s, beta = 0.75); 0: the other diagonal now
  trainable: all          # all | feedback (all but the motion encoder: omega_0, mu stay) | robot_encoder

critic:
  kind: recurrent         # recurrent (ISG MLP -> GRU over the last K actions + a) | mlp
  history: 8              # K past actions
  extra_keys: [base_lin_vel, foot_contact, mean_velocity]   # privileged keys the critic reads besides the actor's
  state_hidden: [128]
  hidden_size: 64
  head_hidden: [64]
  mlp_hidden: [256, 256]  # kind=mlp
  twin: true              # TD3's twin critics: the TD target takes the smaller of the two target values (false: DDPG)

exploration:
  kind: gaussian          # gaussian | ou
  sigma_init: 0.05        # rad
  sigma_end: 0.01
  annealing_iterations: 60
  ou_theta: 0.15

collector:
  total_frames: 96000     # env frames of the whole run
  backend: local          # local | ray (TorchRL's RayCollector: workers anywhere on a Ray cluster; `distributed` extra)
  num_workers: 1          # local: > 1 MultiSyncCollector, one process per worker; ray: Ray actors (one CPU each)
  ray_address: null       # backend=ray: null (the running cluster, or a new local one) | auto | ray://head:10001
  warmup_frames: 3200     # frames before the first update
  warmup_policy: policy   # policy (the noisy actor) | random (uniform in the joint ranges)

replay_buffer:
  size: 200000
  memmap: false           # true: LazyMemmapStorage under outputs/<run>/ddpg/replay_scratch
  sampler: random         # random transitions | slice (trajectory slices, recurrent-mode actor)
  slice_len: 8

optim:
  batch_size: 256
  utd_ratio: 0.25         # gradient updates per collected frame
  actor_lr: 1.0e-5
  critic_lr: 1.0e-3
  weight_decay: 0.0
  gamma: 0.97
  tau: 0.005
  max_grad_norm: 1.0
  loss_function: l2
  critic_warmup_updates: 2000   # critic-only updates before the actor learns
  policy_delay: 2         # TD3: the actor and the target networks step every policy_delay-th update (1: DDPG)
  target_noise: 0.05      # TD3: rad, std of the smoothing noise on the target action (0: none, DDPG); [choose] the
                          # exploration's sigma_init (TD3's 0.2 is for actions in [-1, 1]: 0.16 rad here, 3x it)
  noise_clip: 0.1         # TD3: rad, the smoothing noise clipped to +-noise_clip (2 sigma; TD3: 2.5 sigma)
  bc_weight: 100.0        # x mean squared deviation (rad^2) from the initial actor's actions (0: off)
  compile: true           # torch.compile the update's losses: same numbers, faster (benchmarks/update_speed.py)

logger:
  backend: csv            # csv | tensorboard | wandb (optional packages)
  eval_every: 10          # collector iterations between deterministic evaluations
  eval_episodes: 2         # robots per evaluation command
  eval_seconds: 5.0
  eval_speeds: [0.05, 0.2, 0.1, 0.1, 0.0]      # m/s: the evaluation commands [v_forward, yaw_rate], paired
  eval_yaw_rates: [0.0, 0.0, 0.4, -0.4, 0.4]   # rad/s   (slow, fast, left, right, turning in place)
  checkpoint_every: 2000  # gradient updates between checkpoints
  progress: true
