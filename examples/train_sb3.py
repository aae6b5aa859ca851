"""Stable-Baselines3 on cotwin's environment, as an RL user would start: ``gym.make`` the registered id,
train TD3 or SAC, save the model, and let ``cotwin compare`` score it beside cotwin's own agents.

The budget is the shipped DDPG's by default (76,800 env steps: 1,600 building-days of 48 slots). The
environment is the default task (the shipped agents' observation, action map and reward). Like cotwin's
trainers, the model kept is the best on the scenario's validation days: every ``--eval-every`` steps the
current policy runs the five validation days as one episode with the shaping off, so that its return is
``-(total cost + W tdis) x reward_scale``, the score cotwin's trainers select by. SB3's defaults
otherwise (TD3 with Gaussian action noise of 0.1, as SB3's documentation does; SAC as it comes).

    python examples/train_sb3.py --algo td3 --out runs/sb3-td3        # writes runs/sb3-td3.zip (+ .env.json)
    cotwin compare --controllers ddpg,sb3-td3=runs/sb3-td3.zip --days 12

Needs ``pip install 'cotwin[sb3]'`` (stable-baselines3).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


def train(algo: str = "td3", steps: int = 76_800, seed: int = 1, out: str | None = None,
          scenario: str = "kolkata-summer", eval_every: int = 7_680, env_options: dict | None = None,
          progress: bool = False) -> dict:
    """Train SB3 ``algo`` on the environment for ``steps`` env steps; save ``<out>.zip`` (the best on the
    validation days) and ``<out>.zip.env.json`` (the task options); return a summary."""
    import torch
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise

    import twin.env  # noqa: F401  (registers the ids)

    torch.set_num_threads(1)
    options = dict(env_options or {})
    env = gym.make("cotwin/Microgrid-v0", scenario=scenario, split="train", **options)
    days = len(env.unwrapped.core.scenario.validation_days)
    eval_env = Monitor(gym.make("cotwin/Microgrid-v0", scenario=scenario, split="validation", episode_days=days,
                                **{**options, "soc_shaping": False}))
    shape = env.action_space.shape
    if algo == "td3":
        model = TD3("MlpPolicy", env, seed=seed, device="cpu", verbose=0,
                    action_noise=NormalActionNoise(np.zeros(shape), 0.1 * np.ones(shape)))
    elif algo == "sac":
        model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    else:
        raise ValueError(f"algo must be td3 or sac, got {algo!r}")
    best_dir = Path(out).parent / f".{Path(out).name}-best" if out else None
    callbacks = []
    if eval_every and out:
        callbacks.append(EvalCallback(eval_env, n_eval_episodes=1, eval_freq=eval_every, deterministic=True,
                                      best_model_save_path=str(best_dir), log_path=str(best_dir),
                                      verbose=0))  # log_path: else SB3 keeps no evaluation history
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps, callback=callbacks or None, progress_bar=progress)
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    summary = {"algo": algo, "steps": steps, "seed": seed, "scenario": scenario, "wall_s": wall_s, "cpu_s": cpu_s,
               "env_steps_per_cpu_s": steps / cpu_s, "env_options": options}
    if out:
        path = Path(out).with_suffix(".zip")
        path.parent.mkdir(parents=True, exist_ok=True)
        best = best_dir / "best_model.zip" if best_dir else None
        if best is not None and best.exists():
            best.replace(path)
            summary["selected"] = "best on the validation days"
            summary["validation_evaluations"] = np.asarray(callbacks[0].evaluations_results).tolist()
            summary["validation_timesteps"] = np.asarray(callbacks[0].evaluations_timesteps).tolist()
        else:
            model.save(str(path))
            summary["selected"] = "last"
        Path(str(path) + ".env.json").write_text(json.dumps(options))
        summary["model"] = str(path)
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algo", choices=["td3", "sac"], default="td3")
    ap.add_argument("--steps", type=int, default=76_800, help="env steps (default: the shipped DDPG's budget)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default="kolkata-summer")
    ap.add_argument("--eval-every", type=int, default=7_680, help="env steps between validation evaluations")
    ap.add_argument("--out", required=True, help="model path without .zip")
    args = ap.parse_args(argv)
    s = train(args.algo, args.steps, args.seed, args.out, args.scenario, args.eval_every, progress=False)
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
