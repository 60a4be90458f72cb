"""`make demo`: short pre-training, calibration, the speed loop's estimator, DDPG fine-tuning, evaluation and
outputs/<run>/report.md, end to end.

    .venv/bin/python recipes/demo.py --run demo           # ~12 min on 2 CPU cores (11.5 measured)
    .venv/bin/python recipes/demo.py --run tiny --quick   # a seconds-long smoke run of the same pipeline

Stages (each the package's job behind the recipe, with the recipe's config file plus the overrides below):
1. `pretrain.py` Experiment 9 with its config file's 3000 + 600 iterations (a shorter fit, 400 + 150, converged
   on the trajectory loss but left the fastest trot of the gait library out of the calibrated network's reach);
2. `calibrate.py`: the closed-loop command calibration of that network's motion encoder;
3. `train_speed_estimator.py` for the calibrated network (`SPEED_OVERRIDES`: half its config's robots);
4. `train_ddpg.py` from the calibrated checkpoint over the whole command space, the first 10 of its config
   file's 60 iterations (`DDPG_OVERRIDES`);
5. `evaluate.py` preset=demo: gait controller, pre-trained, calibrated and fine-tuned DNN-CPG on walk and rough,
   a small command grid (5 episodes a cell); then the calibrated network under domain randomisation (the training
   ranges) behind the heading hold, without and with the speed loop (`ROBUST_OVERRIDES`);
6. the report: comparison table, training curves, plots and the video.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from meped_rl.assets import actuator_ranges
from meped_rl.training import calibration_run, ddpg_run, grid, speed_estimation_run
from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.ddpg import SCHEMA as DDPG_SCHEMA
from meped_rl.training.ddpg import check_consistency as check_ddpg_consistency
from meped_rl.training.report import plot_training_curves, text_table, write_report

HERE = Path(__file__).resolve().parent
CONFIGS = HERE / "configs"

PRETRAIN_OVERRIDES = ["progress=false"]  # pretrain.yaml's Experiment 9 as it is (3000 + 600 iterations)
#: The first 10 of train_ddpg.yaml's 60 iterations (``collector.total_frames`` only stops the run: the 10 are that
#: run's first 10, number for number). In the 60-iteration TD3 run from the demo's calibrated network (seed 0)
#: model selection kept iteration 10, the only one meeting the criterion; at iterations 20-50 the selection
#: commands' speed error was 9.2-12 % (iteration 10: 9.9 %, the start: 4.7 %) and the yaw-rate error rose
#: 0.026 -> 0.042 rad/s. The 60 iterations took 20 min on 2 cores, and 20 of them 16 min for the whole demo,
#: over its 15-minute budget; the 10 keep the same selected actor and the same evaluation table.
DDPG_OVERRIDES = ["collector.total_frames=16000"]
#: 256 robots a task instead of 384: 1.5 min instead of 2.5 on one core (the three 384-robot estimators of
#: docs/RESULTS.md "The speed loop" held 83-87 % of held-out robots' estimates within 10 %).
SPEED_OVERRIDES = ["estimation.robots=256"]
#: The randomised rows: the calibrated network behind the hold, without and with the speed loop.
ROBUST_OVERRIDES = ["policies=[calibrated]", "randomization=[true]", "heading_hold.enabled=[true]",
                    "speed_loop.enabled=[false,true]", "plots=false", "video.enabled=false"]
QUICK = {
    "pretrain": ["full.iterations=10", "full.encoder_iterations=5", "figures=false"],
    "ddpg": ["env.num_envs=2", "env.episode_steps=20", "collector.total_frames=120", "collector.warmup_frames=40",
             "optim.batch_size=16", "optim.utd_ratio=0.1", "optim.critic_warmup_updates=2", "logger.eval_every=1",
             "logger.eval_episodes=2", "logger.eval_seconds=0.4", "logger.eval_speeds=[0.1]",
             "logger.eval_yaw_rates=[0.0]", "logger.checkpoint_every=1000",
             "logger.progress=false", "critic.history=2", "critic.state_hidden=[16]", "critic.hidden_size=8",
             "critic.head_hidden=[8]", "optim.compile=false"],
    "speed": ["estimation.tasks=[walk]", "estimation.robots=4", "estimation.seconds=1.0", "estimation.window=10",
              "estimation.iterations=5"],
    "calibrate": ["calibration.speeds=[0.0,0.1]", "calibration.yaw_rates=[0.0,0.3]", "calibration.episodes=1",
                  "calibration.seconds=1.2", "calibration.settle=0.2", "calibration.rounds=1",
                  "calibration.samples=20", "calibration.iterations=5", "figures=false"],
    "eval": ["preset=quick", "episodes=2", "seconds=0.4", "settle=0.2", "heading_hold.enabled=[false,true]",
             "video.seconds=0.2", "video.height=48", "video.width=64"],
}


def _load_average() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="demo", help="outputs go to outputs/<run>/")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("--quick", action="store_true", help="tiny sizes everywhere (a smoke test)")
    parser.add_argument("--ddpg", nargs="*", default=[], help="extra train_ddpg overrides, e.g. optim.actor_lr=1.0e-4")
    args = parser.parse_args(argv)
    root = Path(args.out) / args.run
    stage_times: dict[str, float] = {}
    load: dict[str, str] = {"start": _load_average()}
    t0 = time.perf_counter()

    # 1. pre-training (Experiment 9)
    from meped_rl.training.pretrain_run import SCHEMA as PRETRAIN_SCHEMA
    from meped_rl.training.pretrain_run import check_consistency, run_pretraining

    pre_over = [f"run={args.run}", *PRETRAIN_OVERRIDES, *(QUICK["pretrain"] if args.quick else [])]
    try:
        pre_cfg = load_config(CONFIGS / "pretrain.yaml", PRETRAIN_SCHEMA, pre_over)
        check_consistency(pre_cfg)
        cal_over = [f"run={args.run}", f"checkpoint={root / 'pretrain' / 'checkpoint.pt'}",
                    *(QUICK["calibrate"] if args.quick else [])]
        cal_cfg = load_config(CONFIGS / "calibrate.yaml", calibration_run.SCHEMA, cal_over)
        ddpg_over = [f"run={args.run}", f"actor.checkpoint={root / 'calibrate' / 'checkpoint.pt'}", *DDPG_OVERRIDES,
                     *(QUICK["ddpg"] if args.quick else []), *args.ddpg]
        ddpg_cfg = load_config(CONFIGS / "train_ddpg.yaml", DDPG_SCHEMA, ddpg_over)
        check_ddpg_consistency(ddpg_cfg)
        # the scripted baseline is the gait controller; the grid is evaluate.py's demo (or quick) preset
        eval_over = [f"run={args.run}", f"pretrained_checkpoint={root / 'pretrain' / 'checkpoint.pt'}",
                     f"calibrated_checkpoint={root / 'calibrate' / 'checkpoint.pt'}",
                     f"ddpg_checkpoint={root / 'ddpg' / 'actor_best.pt'}", "preset=demo",
                     *(QUICK["eval"] if args.quick else [])]
        eval_cfg = grid.load_evaluate_config(CONFIGS / "evaluate.yaml", eval_over)
        speed_over = [f"run={args.run}", f"checkpoint={root / 'calibrate' / 'checkpoint.pt'}", *SPEED_OVERRIDES,
                      *(QUICK["speed"] if args.quick else [])]
        speed_cfg = load_config(CONFIGS / "train_speed_estimator.yaml", speed_estimation_run.SCHEMA, speed_over)
        robust_cfg = grid.load_evaluate_config(CONFIGS / "evaluate.yaml", [
            *eval_over, *ROBUST_OVERRIDES, f"speed_loop.checkpoint={root / 'speed_estimator' / 'estimator.pt'}"])
    except (ConfigError, ValueError) as err:
        print(f"demo: {err}", file=sys.stderr)
        return 2
    print("== 1/6 pre-training (Experiment 9)", flush=True)
    tick = time.perf_counter()
    ranges = torch.as_tensor(actuator_ranges(), dtype=torch.float32)
    pre_metrics = run_pretraining(pre_cfg, [pre_cfg.experiment], root / "pretrain", ranges)
    stage_times["pretrain"] = time.perf_counter() - tick

    # 2. command calibration
    print("== 2/6 command calibration", flush=True)
    tick = time.perf_counter()
    cal_metrics = calibration_run.run_calibration(cal_cfg, root / "calibrate")
    stage_times["calibrate"] = time.perf_counter() - tick

    # 3. the speed loop's estimator
    print("== 3/6 speed estimator", flush=True)
    tick = time.perf_counter()
    speed_metrics = speed_estimation_run.run_speed_estimation(speed_cfg, root / "speed_estimator")
    stage_times["speed_estimator"] = time.perf_counter() - tick

    # 4. DDPG fine-tuning
    print("== 4/6 DDPG fine-tuning", flush=True)
    tick = time.perf_counter()
    load["ddpg start"] = _load_average()
    ddpg = ddpg_run.train(ddpg_cfg, root / "ddpg")
    load["ddpg end"] = _load_average()
    stage_times["ddpg"] = time.perf_counter() - tick
    if not (root / "ddpg" / "actor_best.pt").is_file():  # no evaluation met the criterion or ran: use the last
        eval_cfg["ddpg_checkpoint"] = str(root / "ddpg" / "actor_final.pt")

    # 5. evaluation
    print("== 5/6 evaluation", flush=True)
    tick = time.perf_counter()
    results = grid.run_evaluation(eval_cfg, root / "eval")
    results += grid.run_evaluation(robust_cfg, root / "eval_randomised")
    stage_times["evaluate"] = time.perf_counter() - tick
    print(text_table(results), flush=True)

    # 6. report
    print("== 6/6 report", flush=True)
    curves = plot_training_curves(root / "ddpg" / "logs", root / "ddpg" / "training_curves.png",
                                  root / "ddpg" / "eval.jsonl")
    stage_times["total"] = time.perf_counter() - t0
    load["end"] = _load_average()
    report = write_report(
        root / "report.md",
        title=f"MePed DNN-CPG: pre-training, command calibration, speed loop, DDPG fine-tuning (run `{args.run}`)",
        results=results, sections=_sections(args, pre_cfg, pre_metrics, cal_metrics, speed_metrics, ddpg, ddpg_cfg,
                                            eval_cfg, stage_times, load),
        figures=_figures(results, curves, pre_cfg, root),
        video=next((r["video"] for r in results if "video" in r), None))
    (root / "demo_summary.json").write_text(json.dumps({"stage_times_s": stage_times, "load_average": load,
                                                         "ddpg": ddpg, "results": results}, indent=2))
    print(f"report: {report}")
    return 0 if ddpg["status"] == "done" else 3


def _sections(args, pre_cfg, pre_metrics, cal_metrics, speed_metrics, ddpg, ddpg_cfg, eval_cfg, stage_times,
              load) -> list[tuple[str, str]]:
    pre = next(iter(pre_metrics.values()))
    env = ddpg_cfg.env
    dr = env.randomization
    randomised = (f"domain randomisation on (friction ×{list(dr.friction)}, mass ×{list(dr.mass_scale)}, payload "
                  f"{list(dr.payload)} of the robot's mass, servo gain ×{list(dr.servo_gain_scale)}, action delay "
                  f"{list(dr.action_delay)} control steps)" if dr.enabled else "no domain randomisation")
    commands = (
        f"Training commands [v_forward, yaw_rate]: v_forward in {list(env.speed_range)} m/s, yaw rate in "
        f"{list(env.yaw_rate_range)} rad/s, on `{env.task}` ({env.variant}), {randomised}. Pre-training: the "
        f"{pre_cfg.full.source} gaits (`meped_rl/gaits/library.py`: each drive-function gait paired with the forward "
        "speed and yaw rate it reaches in MuJoCo). The table's commands (speeds "
        f"{list(eval_cfg.speeds)} m/s{' and the top speed of the command envelope' if eval_cfg.fastest else ''}"
        " x yaw rates "
        f"{list(eval_cfg.yaw_rates)} rad/s, {eval_cfg.episodes} episodes of {eval_cfg.seconds} s a cell, the first "
        f"{eval_cfg.settle} s left out of the tracking figures and kept in the `*_episode` ones) run on "
        f"evaluation seeds from {eval_cfg.seed}, which no training run uses; commands other than the training ones "
        "measure how far the policy generalises. Each DNN-CPG runs open loop and behind the heading hold "
        f"(`meped_rl.modules.heading_hold`, k_p {eval_cfg.heading_hold.k_p}, k_i {eval_cfg.heading_hold.k_i}): "
        "the IMU heading fed back into the yaw-rate command.")
    train_text = (
        f"Fine-tuning: {ddpg['frames']} env frames in {ddpg['iteration']} collector iterations, {ddpg['updates']} "
        f"gradient updates, {ddpg['wall_time_s']:.0f} s ({ddpg['frames_per_s']:.0f} frames/s while collecting, "
        f"{ddpg['updates_per_s']:.1f} updates/s while learning); status: {ddpg['status']}. Critic: "
        f"{ddpg_cfg.critic.kind} (K = {ddpg_cfg.critic.history}); actor lr {ddpg_cfg.optim.actor_lr}, critic lr "
        f"{ddpg_cfg.optim.critic_lr}, {ddpg_cfg.optim.critic_warmup_updates} critic-only warm-up updates, "
        f"exploration {ddpg_cfg.exploration.kind} σ {ddpg_cfg.exploration.sigma_init}→{ddpg_cfg.exploration.sigma_end}"
        f" rad; reward weights {dict(ddpg_cfg.env.reward_weights)}. The fine-tuned policy evaluated here is"
        " `ddpg/actor_best.pt`, selected on the periodic training"
        " evaluations (episodes of their own seeds, not those of the table): actors meeting the criterion (walks, and"
        " stability and COT better than the initial actor's on the same episodes) first, then walking ones, then by"
        " the training objective (per-step reward + mean-velocity term).")
    machine = (
        "Stage wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in stage_times.items()) +
        f". CPU: {os.cpu_count()} cores ({platform.processor() or platform.machine()}), torch threads "
        f"{ddpg_cfg.threads}; load average (1/5/15 min) " + "; ".join(f"{k}: {v}" for k, v in load.items()) + ".")
    pre_text = (f"Pre-training (Experiment 9): final trajectory NMSE {pre['final']['trajectory_nmse']:.2e},"
                f" held-out NMSE {pre['heldout']['trajectory_nmse']:.2e}, {pre['wall_time_s']:.0f} s.")
    first, last = cal_metrics["rounds"][0], cal_metrics["rounds"][-1]
    cal_text = (f"Command calibration (`meped_rl/training/calibration.py`): {len(cal_metrics['rounds']) - 1} rounds "
                "of measuring the network's achieved speed and yaw rate on a grid of commands (training seeds), "
                "correcting each command by 0.7 of the error it leaves and re-fitting the motion encoder alone. "
                f"On that grid: mean |speed error| {first['speed_error_mean']:.0%} → {last['speed_error_mean']:.0%}, "
                f"mean |yaw-rate error| {first['yaw_rate_error_abs_mean']:.3f} → "
                f"{last['yaw_rate_error_abs_mean']:.3f} rad/s, {cal_metrics['wall_time_s']:.0f} s.")
    speed_text = (
        "Speed loop (`meped_rl/modules/speed_loop.py`): an MLP estimates the forward speed from what the robot senses "
        "over 0.6 s (IMU, the joint targets it sent, the command), fitted on rollouts of the calibrated network on "
        f"nominal and randomised robots (training seeds; {speed_metrics['samples']} windows, "
        f"{speed_metrics['wall_time_s']:.0f} s): held-out RMSE {speed_metrics.get('heldout_rmse', float('nan')):.3f} "
        f"m/s, {speed_metrics.get('heldout_bias_within_10pct', float('nan')):.0%} of held-out robots' mean estimates "
        "within 10 % of their speed. The loop integrates the gap to the command into a gain on the forward command. "
        "The table's randomised rows (`randomised: yes`, the training ranges of domain randomisation) show the "
        "calibrated network behind the heading hold without and with it.")
    return [("Commands", commands), ("Pre-training", pre_text), ("Command calibration", cal_text),
            ("Speed loop", speed_text), ("Fine-tuning", train_text), ("Machine and timings", machine)]


def _figures(results, curves, pre_cfg, root) -> list[tuple[str, Path]]:
    figs: list[tuple[str, Path]] = []
    if curves is not None:
        figs.append(("DDPG training curves", curves))
    command_map = root / "calibrate" / "command_map.png"
    if command_map.is_file():
        figs.append(("Command calibration: commanded vs achieved on the calibration grid, before and after",
                     command_map))
    trajectories = root / "pretrain" / pre_cfg.experiment / "trajectories.png"
    if trajectories.is_file():
        figs.append(("Pre-training: predicted vs ideal joint trajectories (held-out gait)", trajectories))
    for r in results:
        for p in r.get("plots", []):
            hold = " + heading hold" if r.get("heading_hold") else ""
            figs.append((f"{r['policy']}{hold} on {r['task']}: {Path(p).stem.replace('_', ' ')}", Path(p)))
    return figs


if __name__ == "__main__":
    raise SystemExit(main())
