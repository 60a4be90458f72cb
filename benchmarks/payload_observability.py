"""Can the DNN-CPG's inputs tell the randomised robot apart? A regression of the randomised parameters on what
the actor reads, over one gait period.

A DNN-CPG network walks the default training env under the training ranges of domain randomisation
(``recipes/configs/train_ddpg.yaml``'s ``env.randomization``: friction, per-body mass, payload, servo gains,
action delay), flat ground, straight ahead at a few commanded speeds, training seeds, deterministic actor. For
each robot the features are the means and standard deviations, over the last ``--window`` control steps of the
episode (0.6 s: one gait period at 0.1 m/s), of

- ``measured``: the robot-state inputs the actor reads in the simulator (MuJoCo's joint angles and their change,
  the IMU: orientation, angular velocity, linear acceleration), plus the command;
- ``imu``: the IMU and the command alone;
- ``deployable``: what the robot itself has (the Mega's ``joint_pos`` is the last target sent and
  ``joint_pos_delta`` its change; the SG90s give no position feedback): the targets (the actions) and the IMU.

Targets: the robot's mass over the nominal one (per-body mass scale and payload together), the friction factor,
the servo gains' mean scale, and the achieved forward speed over the commanded one. Ridge regression on
standardised features, the ridge chosen by 5-fold cross-validation on the training robots; R^2 on held-out robots
(the last third). R^2 near 0 means the inputs carry no linear trace of the parameter over a gait period; a
recurrent actor could do better than a linear read-out, none can do better than the information there is.

What an estimate is worth: the share of held-out robots whose speed is within 10 % of the command, as they walk
and after dividing their speed by the estimated ratio (a first-order bound on a speed loop closed on the
estimate: the gait at the corrected command is taken to keep its ratio). Also the speed ratio's R^2 on the
randomised parameters themselves (what an oracle that knew them could explain
of the speed spread) and the spread of the speed ratio.

    .venv/bin/python benchmarks/payload_observability.py --checkpoint outputs/demo/calibrate/checkpoint.pt

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS
from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.training.evaluation import heading_steps, set_fixed_commands
from meped_rl.training.pretrain import load_pretrained_core
from meped_rl.training.speed_estimation import TRAINING_RANDOMIZATION

IMU_KEYS = ("orientation", "angular_velocity", "linear_acceleration")


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray) -> float:
    """Held-out R^2 of a ridge regression of ``y`` on standardised ``x``, the ridge picked by 5-fold CV."""
    pred = ridge_predict(x, y, train, test)
    return float(1.0 - ((pred - y[test]) ** 2).sum() / ((y[test] - y[test].mean()) ** 2).sum())


def ridge_predict(x: np.ndarray, y: np.ndarray, train: np.ndarray, test: np.ndarray) -> np.ndarray:
    """The held-out predictions ``y[test]`` of a ridge regression fitted on ``train`` (:func:`ridge_r2`)."""
    mean, std = x[train].mean(0), x[train].std(0) + 1e-9
    z = (x - mean) / std
    y_mean = y[train].mean()

    def fit(rows: np.ndarray, alpha: float) -> np.ndarray:
        a = z[rows]
        return np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ (y[rows] - y_mean))

    folds = np.array_split(train, 5)
    best, best_err = 1.0, np.inf
    for alpha in (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0):
        err = 0.0
        for k, fold in enumerate(folds):
            rest = np.concatenate([f for j, f in enumerate(folds) if j != k])
            err += float(((z[fold] @ fit(rest, alpha) + y_mean - y[fold]) ** 2).sum())
        if err < best_err:
            best, best_err = alpha, err
    return z[test] @ fit(train, best) + y_mean


def window_features(x: torch.Tensor) -> np.ndarray:
    """Per-robot mean and standard deviation over the window of ``x [E, W, F]`` -> ``[E, 2F]``."""
    return torch.cat([x.mean(1), x.std(1)], -1).double().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="outputs/demo/calibrate/checkpoint.pt")
    parser.add_argument("--robots", type=int, default=240)
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.06, 0.1, 0.15])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--window", type=int, default=30, help="control steps (0.6 s)")
    parser.add_argument("--seed", type=int, default=200_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    tick = time.perf_counter()
    commands = [(args.speeds[i % len(args.speeds)], 0.0) for i in range(args.robots)]
    env = make_env("walk", "simplified", seed=args.seed, num_envs=args.robots, time_limit=args.seconds + 1.0,
                   reward="task", command={"forward_range": FORWARD_LIMITS, "yaw_rate_range": YAW_RATE_LIMITS,
                                           "fixed": commands[0]},
                   randomization=TRAINING_RANDOMIZATION)
    set_fixed_commands(env, commands)
    actor = make_dnn_cpg_actor(env, core=load_pretrained_core(args.checkpoint))
    env.append_transform(actor.make_tensordict_primer())
    steps = int(round(args.seconds / CONTROL_TIMESTEP))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, actor, break_when_any_done=False)
    base = env.base_env
    params = []
    for robot in base.robots:
        model, nominal = robot.physics.model, robot.task._nominal
        params.append((model.body_mass.sum() / nominal["body_mass"].sum(),
                       model.geom_friction[0, 0] / nominal["geom_friction"][0, 0],
                       float(np.mean(model.actuator_gainprm[:, 0] / nominal["gain"]))))
    params = np.array(params)
    env.close()
    win = slice(steps - args.window, steps)
    settle = int(round(2.0 / CONTROL_TIMESTEP))
    along = heading_steps(td)[0][:, settle:]
    command = torch.tensor([c[0] for c in commands], dtype=torch.float64)
    ratio = (along.sum(-1) / ((steps - settle) * CONTROL_TIMESTEP) / command).numpy()
    cmd = td["command"][:, win]
    imu = torch.cat([td[k][:, win].reshape(args.robots, args.window, -1) for k in IMU_KEYS], -1)
    measured = torch.cat([td["joint_pos"][:, win], td["joint_pos_delta"][:, win], imu, cmd], -1)
    action = td["action"][:, win]
    previous = td["action"][:, steps - args.window - 1: steps - 1]
    features = {"measured": window_features(measured), "imu": window_features(torch.cat([imu, cmd], -1)),
                "deployable": window_features(torch.cat([action, action - previous, imu, cmd], -1))}
    order = np.random.default_rng(0).permutation(args.robots)
    train, test = np.sort(order[: 2 * args.robots // 3]), np.sort(order[2 * args.robots // 3:])
    targets = {"mass_ratio": params[:, 0], "friction": params[:, 1], "servo_gain": params[:, 2], "speed_ratio": ratio}
    result: dict[str, object] = {"checkpoint": args.checkpoint, "robots": args.robots, "speeds": args.speeds,
                                 "window_steps": args.window, "seed": args.seed}
    for name, x in features.items():
        result[f"r2_{name}"] = {t: round(ridge_r2(x, y, train, test), 3) for t, y in targets.items()}
    result["within_10pct_as_walked"] = round(float((np.abs(ratio[test] - 1) <= 0.1).mean()), 3)
    for name in ("measured", "deployable"):
        estimate = ridge_predict(features[name], ratio, train, test)
        result[f"within_10pct_corrected_{name}"] = round(float((np.abs(ratio[test] / estimate - 1) <= 0.1).mean()), 3)
    result["speed_ratio_r2_on_parameters"] = round(ridge_r2(params, ratio, train, test), 3)
    result["speed_ratio_mean"] = round(float(ratio.mean()), 3)
    result["speed_ratio_std"] = round(float(ratio.std()), 3)
    result["speed_ratio_corr_mass"] = round(float(np.corrcoef(params[:, 0], ratio)[0, 1]), 3)
    result["speed_ratio_corr_friction"] = round(float(np.corrcoef(params[:, 1], ratio)[0, 1]), 3)
    result["wall_s"] = round(time.perf_counter() - tick, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
