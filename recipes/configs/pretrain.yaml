# Supervised pre-training of the DNN-CPG (SPEC §3, report sec. 3.3.2).
# Every knob with its default. Override on the command line: key=value or section.key=value, e.g.
#   .venv/bin/python recipes/pretrain.py experiment=id1 simple.iterations=500
# Write floats with a dot (1.0e-3): plain YAML reads 1e-3 as a string.

run: default            # outputs go to outputs/<run>/pretrain/
experiment: exp9        # id1..id4 (Table 3.2, simple DNN-CPG) or exp5..exp10 (full DNN-CPG); --all runs all
select: null            # full run copied to outputs/<run>/pretrain/checkpoint.pt for DDPG; null: the
                        # experiment this job runs (exp9 with --all, the report's best)
seed: 0
threads: 2              # torch CPU threads
log_every: 10           # iterations between logged scalars
progress: true          # tqdm progress bars
figures: true           # loss.png and trajectories.png per run

simple:                 # Table 3.2: Fig. 3.7 network, input (omega_0 from the FFT, mu)
  dt: 0.001             # s (Table 3.2)
  steps: 500            # trajectory length of IDs 1-3 (ID 4: five periods of each gait)
  lr: 0.001             # Table 3.2
  iterations: 1500      # Adam steps (not given by the report)
  theta_hip: 0.5236     # rad, 30 deg (the author's public code)
  theta_knee: 0.5236    # rad, 30 deg
  activation: split_tanh

full:                   # Experiments 5-10: Fig. 3.8 network (no vision), the DDPG actor
  dt: 0.02              # s, the env's control period: the CPG steps once per control step
  window: 64            # steps per gait sequence (1.28 s: longer than the slowest library period, 1.2 s;
                        # source=schedule needs 80, its slowest period is 1.6 s)
  source: library       # library: the gaits measured in MuJoCo (meped_rl/gaits/gait_library_<variant>.json),
                        # each paired with the command it really achieves [v_forward, yaw_rate];
                        # schedule: the eq. 3.12-labelled walk schedule below (straight only)
  library:
    variant: simplified
    patterns: [trot, stand]   # library gait patterns fitted, any of walk, trot, stand (meped_rl.gaits.dataset)
    held_out_positions: [0.375, 0.625]   # every gait at these schedule positions: between library points
    min_forward_speed: -0.01  # m/s: the fast trots steered at +-1 walk backwards; left out
    max_yaw_rate: 1.0         # rad/s
  train_points: 16      # gaits on the schedule; the 15 midpoints are the held-out set
  theta_ref: 0.25       # rad: mu target = (theta_hip / theta_ref)^2
  schedule:             # slowest -> fastest, each linear; speed (eq. 3.12) rises monotonically
                        # from 0.0116 to 0.101 m/s: covers the env's commands (0.02-0.10 m/s)
    period: [1.6, 0.6]  # s, T = T_st + T_sw
    duty_factor: [0.75, 0.75]  # beta = 0.75 throughout: never two legs of one side in the air (at
                        # beta = 0.75 the peak hip speed is 2 pi v / L_T, 101 rad/s per m/s, so the
                        # servo's 10.47 rad/s caps eq. 3.12 at ~0.10 m/s)
    theta_hip: [0.15, 0.49]    # rad (peak hip speed pi theta_h / T_sw: 10.3 rad/s at the fast end)
    theta_knee: [0.3, 0.47]    # rad (peak knee speed pi theta_k / T_sw: 9.8 rad/s at the fast end)
    max_joint_speed: 10.47     # rad/s, the SG90 no-load speed of the MJCF (assets/meped/README.md)
  encoder_iterations: 600    # procedure 2: motion-encoder-only phase
  iterations: 3000      # Adam steps of the (main) phase (its effect on the top speed: docs/RESULTS.md)
  lr_decay: 0.95        # x0.95 ...
  lr_decay_every: 20    # ... every 20 steps (experiments 5, 6, 9)
  model:
    num_oscillators: 12
    motion_hidden: [64, 64]
    motion_embedding: 16
    robot_hidden: [64]
    robot_embedding: 16
    mlp_hidden: [64]
    activation: split_tanh   # split_tanh | split_relu | modrelu
    omega_range: [1.0, 20.0] # rad/s, bounds of the motion encoder's omega_0
    mu_range: [0.1, 8.0]     # must contain the mu targets (theta_hip / theta_ref)^2: 0.36 .. 5.48
