# Closed-loop command calibration of a pre-trained DNN-CPG's motion encoder (meped_rl.training.calibration).
# Every knob with its default. Override on the command line: key=value or section.key=value, e.g.
#   .venv/bin/python recipes/calibrate.py run=test calibration.rounds=1
# Write floats with a dot (1.0e-3).

run: default              # outputs go to outputs/<run>/calibrate/
checkpoint: outputs/default/pretrain/checkpoint.pt   # the pre-training checkpoint to calibrate
threads: 1                # torch CPU threads
figures: true             # command_map.png

calibration:
  speeds: [0.0, 0.03, 0.06, 0.1, 0.14, 0.18, 0.21, 0.24]   # m/s: the measured grid x ... (0.24: the fastest
                                                          # straight trot, the envelope's cap at yaw rate 0)
  yaw_rates: [-0.5, -0.25, 0.0, 0.25, 0.5]            # rad/s (commands served: this box, below the envelope)
  episodes: 2             # robots per grid command
  seconds: 6.0            # per episode, of which ...
  settle: 2.0             # ... the first seconds (the start from standing) are not measured
  rounds: 3               # measure -> correct -> fit rounds
  gain: 0.7               # lambda: each command moves by this fraction of the error it leaves
  smoothing: 1.0e-2       # of the thin-plate spline through the measured map (grid-scaled units)
  samples: 2000           # random commands in the box added to the grid for the encoder fit
  iterations: 1000        # Adam steps of the motion-encoder fit (cosine-annealed) ...
  lr: 3.0e-3              # ... from this rate
  seed: 0                 # robot seeds seed + k (training seeds: never the evaluation's, from 10^9)
  task: walk              # the measuring env: flat ground, nominal robot
  variant: simplified     # simplified | meped (the four-bar model)
  envelope: true          # cap the grid and the served commands at the supported command envelope
                          # (meped_rl.envs.command.SUPPORTED_ENVELOPE): faster commands get the cap's gait
  past_peak: false        # false: no correction asks for a faster command than the one the measured map walks
                          # fastest at
  joint_feedback: measured  # what joint_pos observes while measuring: measured (MuJoCo's angles) | targets (the
                          # last target sent: what the MePed's servos let the robot know)
randomization:            # the measuring robots' domain randomisation, drawn per robot (train_ddpg.yaml's ranges)
  enabled: false          # false: the nominal robot; true: the map is the randomised robots' mean
  friction: [0.5, 1.25]
  mass_scale: [0.8, 1.2]
  payload: [0.0, 0.5]
  servo_gain_scale: [0.8, 1.2]
  action_delay: [1, 2]
