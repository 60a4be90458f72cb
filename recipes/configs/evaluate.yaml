# Deterministic evaluation of MePed policies: scripted drive-function gait, pre-trained DNN-CPG, DDPG-fine-tuned.
# Every knob with its default; override on the command line, e.g.
#   .venv/bin/python recipes/evaluate.py run=demo episodes=4 speeds=[0.05,0.1] tasks=[walk]
# Write floats with a dot (1.0e-3).

run: default               # outputs go to outputs/<run>/eval/
seed: 12345                # episode i uses seed + i (different from the training seeds)
threads: 1
variant: simplified
policies: [scripted, pretrained, ddpg]   # any of scripted | pretrained | ddpg
pretrained_checkpoint: outputs/default/pretrain/checkpoint.pt
ddpg_checkpoint: outputs/default/ddpg/actor_best.pt   # actor_best.pt or actor_final.pt of train_ddpg
tasks: [walk, rough]
speeds: [0.1]              # m/s, commanded straight ahead
episodes: 10               # per policy x task x speed
seconds: 8.0               # per episode
reward_weights:            # the locomotion reward whose per-step mean is reported (train_ddpg's, but
  stability: 10.0          # its mean-velocity term: the table shows the mean speed itself)
  energy: 0.01
  velocity: 0.0
  task: 0.0
scripted:
  source: schedule         # schedule: the pre-training gait schedule at each speed (eq. 3.12) | fixed: below
  t_stance: 0.45           # s (fixed)
  t_swing: 0.15            # s
  theta_hip: 0.3           # rad
  theta_knee: 0.7          # rad
plots: true                # joints, velocity, ZMP, reward terms per policy x task (first speed)
video:
  enabled: true
  policy: ddpg             # which policy is filmed (on the first task and speed)
  height: 240
  width: 320
  seconds: 6.0             # filmed at 25 frames/s (every second control step)
