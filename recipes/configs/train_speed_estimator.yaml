# The speed loop's estimator (meped_rl.training.speed_estimation): rollouts of a DNN-CPG network on nominal and
# randomised robots, an MLP from what the robot senses over 0.6 s to its forward speed. Every knob with its default.
# Override on the command line: key=value or section.key=value, e.g.
#   .venv/bin/python recipes/train_speed_estimator.py run=test estimation.robots=64
# Write floats with a dot (1.0e-3).

run: default              # outputs go to outputs/<run>/speed_estimator/
checkpoint: outputs/default/calibrate/checkpoint.pt   # the network the loop drives (recipes/calibrate.py's)
threads: 1

estimation:
  tasks: [walk, rough]    # one batched env of `robots` robots per task
  variant: simplified
  robots: 384
  seconds: 10.0           # per episode
  settle: 0.0             # s before the first window starts (0: the start from standing is in the data)
  speed_range: [0.02, 0.3]      # m/s, each robot's fixed command drawn uniformly from these ...
  yaw_rate_range: [-0.5, 0.5]   # rad/s ... (wider than the loop's gain range x the commands it serves)
  nominal_share: 0.25     # robots without randomisation
  window: 30              # control steps the estimator averages over (0.6 s)
  stride: 5               # steps between two windows of one robot
  hidden: [64, 64]        # tanh MLP widths
  iterations: 4000        # Adam steps (cosine-annealed) ...
  batch_size: 512
  lr: 3.0e-3              # ... from this rate
  weight_decay: 1.0e-5
  holdout: 0.2            # share of each task's robots held out for the report
  seed: 0                 # robot i of task k seeded seed + k robots + i (training seeds); seeds the fit

randomization:            # the randomised robots' ranges (train_ddpg.yaml's)
  friction: [0.5, 1.25]
  mass_scale: [0.8, 1.2]
  payload: [0.0, 0.5]
  servo_gain_scale: [0.8, 1.2]
  action_delay: [1, 2]
  obs_noise_std: 0.0      # Gaussian noise on the IMU (and joint) readings, in their units; fitted with 0.02 the
                          # loop keeps most of its gain under that noise (docs/RESULTS.md "The speed loop")
