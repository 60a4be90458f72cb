# The evaluation grid of commandable locomotion (recipes/evaluate.py): policies x tasks x variants x domain
# randomisation x commands [v_forward m/s, yaw_rate rad/s]. Every knob with its default; override on the
# command line, e.g.
#   .venv/bin/python recipes/evaluate.py preset=quick                      # a few seconds
#   .venv/bin/python recipes/evaluate.py policies=[scripted] episodes=5 variants=[simplified]
# Write floats with a dot (1.0e-3).

run: default               # outputs go to outputs/<run>/eval/
seed: 1000000000           # episode k of cell c: robot seed seed + c * episodes + k (evaluation seeds only)
threads: 1
variants: [simplified, meped]
policies: [scripted, pretrained, calibrated, ddpg]   # scripted: the gait controller on the measured library
pretrained_checkpoint: outputs/default/pretrain/checkpoint.pt
calibrated_checkpoint: outputs/default/calibrate/checkpoint.pt   # recipes/calibrate.py of the pre-trained one
ddpg_checkpoint: outputs/default/ddpg/actor_best.pt   # actor_best.pt or actor_final.pt of train_ddpg
tasks: [walk, rough]
speeds: [0.02, 0.03, 0.05, 0.08, 0.10]   # m/s
fastest: true              # also, per yaw rate, the fastest supported speed: the library's fastest straight trot
                           # capped by the command envelope (0.240 m/s straight, 0.188 m/s at |yaw rate| >= 0.15)
yaw_rates: [-0.4, -0.2, 0.0, 0.2, 0.4]  # rad/s; every speed x every yaw rate is a cell
randomization: [false, true]            # each cell with the ranges below off and on
joint_feedback: measured   # what joint_pos / joint_pos_delta observe: measured (MuJoCo's angles) | targets (the last
                           # joint target sent and its change: what the MePed's servos let the robot know)
randomization_ranges:      # those of train_ddpg.yaml's env.randomization (drawn per episode)
  friction: [0.5, 1.25]    # x the nominal sliding friction
  mass_scale: [0.8, 1.2]   # x each body's mass and inertia
  payload: [0.0, 0.5]      # a load of this fraction of the robot's mass on the base
  servo_gain_scale: [0.8, 1.2]   # x each servo's position gain (kp and its bias)
  action_delay: [1, 2]     # control steps of 20 ms: 20-40 ms action latency
heading_hold:              # meped_rl.modules.heading_hold: the IMU heading fed back into the yaw-rate command
  enabled: [false, true]   # each DNN-CPG policy open loop and behind the hold (the scripted controller: open loop)
  k_p: 1.0                 # 1/s, yaw rate per radian of heading error
  k_i: 0.5                 # 1/s^2, on the heading error's integral
speed_loop:                # meped_rl.modules.speed_loop: a learned IMU speed estimate fed back into the forward command
  enabled: [false]         # each DNN-CPG policy behind the hold without (false) and/or with (true) the loop in front
  checkpoint: null         # recipes/train_speed_estimator.py's estimator.pt (needed when enabled has true)
  tau: 1.5                 # s, the gain's integral time constant
  gain_range: [0.75, 1.25] # the gain's clip (x the commanded speed)
  v_floor: 0.06            # m/s, the smallest speed the relative error is divided by
  v_min: 0.02              # m/s, slower commands leave the gain as it is
stance:                    # meped_rl.modules.stance: a standing command (|v| < 0.012 m/s, |w| < 0.05 rad/s) holds the
  enabled: true            # stand pose; each DNN-CPG policy's targets blend into it (the scripted controller stands
  blend_time: 0.5          # on its own); s from the gait to the stand pose and back
episodes: 20               # per cell
seconds: 8.0               # per episode
settle: 2.0                # s left out of the speed, yaw-rate and COT figures (the start from the zero pose; the
                           # calibration's window); each row has them over the whole episode too (<key>_episode)
max_robots: 256            # robots of one batched env (the cells' episodes are split into envs of this size)
reward_weights:            # the locomotion reward whose terms the metrics read (stability, ZMP)
  stability: 10.0
  energy: 0.01
  velocity: 0.0
  task: 0.0
plots: true                # tracking, COT vs speed, footfalls, path, rollout plots
path:                      # the top-down path figure: segments straight, left turn, right turn, stop
  durations: [4.0, 4.0, 4.0, 2.0]   # s
  speeds: [0.1, 0.1, 0.1, 0.0]      # m/s
  yaw_rates: [0.0, 0.4, -0.4, 0.0]  # rad/s
  ramp_duration: 0.5       # s, linear ramp between segments
video:
  enabled: true
  policy: ddpg             # which policy is filmed (robot 0 of its first group)
  height: 240
  width: 320
  seconds: 6.0             # filmed at 25 frames/s (every second control step)
