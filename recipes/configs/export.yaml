# recipes/export.py: export a trained DNN-CPG for the robot, validated in closed loop in the simulator.
# Override any key on the command line: python recipes/export.py checkpoint=path/to/ckpt.pt steps=200
checkpoint: outputs/default/pretrain/checkpoint.pt  # written by recipes/pretrain.py (outputs/<run>/pretrain/, run: default)
out_dir: outputs/export                     # artefacts: <name>.pt, <name>.pt2, and <file>.json beside each
name: dnn_cpg                               # file stem only: <out_dir>/<name>.pt, ... (no directories)
formats: [torchscript, torch.export]        # any of: torchscript, torch.export, c (the Arduino firmware's policy)
task: walk                                  # env of the closed-loop check (meped_rl.envs.make_env)
variant: simplified                         # MJCF variant: env and joint ranges (simplified, meped)
seed: 0
command:                                    # the env's command ranges (meped_rl.envs.command.CommandConfig),
  forward_range: [0.0, 0.235]               # m/s, also stored in the artefact: the runner refuses commands outside
  yaw_rate_range: [-0.5, 0.5]               # rad/s
  envelope: true                            # draw below the gaits' envelope, stored in the artefact (the runner refuses above)
steps: 1000                                 # closed-loop validation steps (>= 1)
tolerance: 1.0e-5                           # max |exported - eager| action difference (rad, > 0)
c:                                          # the C export (formats: [c]): fixed point on the ATmega2560
  weight_bits: 8                            # hidden-layer weights, 8 or 16 (the last layer is always 16)
  tolerance: 0.01                           # max |C - eager| joint-target difference over the steps (rad)
  calibration_steps: 300                    # closed-loop steps the fixed-point formats are sized on
