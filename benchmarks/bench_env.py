"""Throughput of the Gymnasium environment and of training through it.

1. One building (``MicrogridEnv``, the default task), random actions: env steps (building-slots) per
   second, wall and CPU time.
2. The vector environment (``MicrogridVectorEnv``) at 256 buildings, random actions: zone-steps
   (buildings x zones x slots) per second.
3. Training through the environment: cotwin's DDPG (default preset, its 16 buildings, 4 updates a
   batched step) against Stable-Baselines3's TD3 (defaults, one building, one update a step) on the same
   environment and task, in env steps per CPU-second, measured in this run (skipped without SB3).

Where the time goes: ``--profile`` prints the top functions of the single-building loop (cProfile).
Single-threaded BLAS and torch. The peers the issue compares with (CityLearn, BEAR) are not needed: their
figures are in docs/learning.md. Prints a table, then one JSON line whose keys carry units.

    python benchmarks/bench_env.py [--episodes 40] [--buildings 256] [--train-episodes 64] [--profile] [--json]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _clock():
    return time.perf_counter(), time.process_time()


def single(episodes: int, seed: int = 0) -> dict:
    from twin.env import MicrogridEnv

    env = MicrogridEnv("kolkata-summer")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (48,) + env.action_space.shape).astype(np.float32)
    t0, c0 = _clock()
    steps = 0
    for _ in range(episodes):
        env.reset()
        done = False
        while not done:
            _, _, _, done, _ = env.step(acts[steps % 48])
            steps += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"steps": steps, "wall_s": wall, "cpu_s": cpu, "env_steps_per_s": steps / wall,
            "env_steps_per_cpu_s": steps / cpu}


def vector(buildings: int, days: int, seed: int = 0) -> dict:
    from twin.env import MicrogridVectorEnv

    venv = MicrogridVectorEnv(buildings, "kolkata-summer")
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (48,) + venv.action_space.shape)
    t0, c0 = _clock()
    steps = 0
    for _ in range(days * 48):
        venv.step(acts[steps % 48])
        steps += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    zone_steps = steps * buildings * venv.task.n
    return {"buildings": buildings, "steps": steps, "wall_s": wall, "cpu_s": cpu,
            "zone_steps_per_s": zone_steps / wall, "zone_steps_per_cpu_s": zone_steps / cpu,
            "env_steps_per_s": steps * buildings / wall}


def train_cotwin(episodes: int) -> dict:
    from controllers.runs import run_train

    c0 = time.process_time()
    s = run_train("ddpg", episodes=episodes, seed=1, validation=False, test_days=0)
    cpu = time.process_time() - c0
    return {"env_steps": s["env_steps"], "updates": s["updates"], "cpu_s": cpu, "env_steps_per_cpu_s":
            s["env_steps"] / cpu}


def train_sb3(steps: int) -> dict | None:
    try:
        import stable_baselines3  # noqa: F401
    except ModuleNotFoundError:
        return None
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from train_sb3 import train

    s = train("td3", steps=steps, seed=1, out=None, eval_every=0)
    return {"env_steps": steps, "updates": steps - 100, "cpu_s": s["cpu_s"], "env_steps_per_cpu_s": steps / s["cpu_s"]}


def profile(episodes: int) -> str:
    import cProfile
    import io
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    single(episodes)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(20)
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=40, help="single-building episodes (days)")
    ap.add_argument("--buildings", type=int, default=256)
    ap.add_argument("--vector-days", type=int, default=2)
    ap.add_argument("--train-episodes", type=int, default=64, help="cotwin DDPG episodes (0: skip training)")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    one = single(args.episodes)
    vec = vector(args.buildings, args.vector_days)
    ours = sb3 = None
    if args.train_episodes:
        ours = train_cotwin(args.train_episodes)
        sb3 = train_sb3(ours["env_steps"])
    if not args.json:
        print(f"bench_env: kolkata-summer, default task (7 zones x 58 features), {os.cpu_count()} cores, load "
              f"{os.getloadavg()[0]:.1f}")
        print(f"{'what':<44}{'steps':>10}{'wall [s]':>10}{'CPU [s]':>10}{'rate':>14}  unit")
        print(f"{'single env, random actions':<44}{one['steps']:>10}{one['wall_s']:>10.2f}{one['cpu_s']:>10.2f}"
              f"{one['env_steps_per_s']:>14,.0f}  env-steps/s (aim >= 5,000)")
        label = f"vector env, {vec['buildings']} buildings"
        print(f"{label:<44}{vec['steps']:>10}{vec['wall_s']:>10.2f}"
              f"{vec['cpu_s']:>10.2f}{vec['zone_steps_per_s']:>14,.0f}  zone-steps/s (aim >= 500,000)")
        for label, r in (("cotwin DDPG training (16 buildings)", ours), ("SB3 TD3 training (1 building)", sb3)):
            if r:
                print(f"{label:<44}{r['env_steps']:>10}{'':>10}{r['cpu_s']:>10.2f}{r['env_steps_per_cpu_s']:>14,.0f}"
                      f"  env-steps/CPU-s")
        if ours and sb3:
            print(f"cotwin DDPG / SB3 TD3: {ours['env_steps_per_cpu_s'] / sb3['env_steps_per_cpu_s']:.1f}x "
                  f"env-steps per CPU-second (aim >= 5x)")
        if args.profile:
            print(profile(max(2, args.episodes // 4)))
    out = {"single_env_steps_per_s": one["env_steps_per_s"], "single_env_steps_per_cpu_s": one["env_steps_per_cpu_s"],
           "vector_buildings": vec["buildings"], "vector_zone_steps_per_s": vec["zone_steps_per_s"],
           "vector_zone_steps_per_cpu_s": vec["zone_steps_per_cpu_s"],
           "cotwin_ddpg_env_steps_per_cpu_s": ours and ours["env_steps_per_cpu_s"],
           "sb3_td3_env_steps_per_cpu_s": sb3 and sb3["env_steps_per_cpu_s"],
           "ddpg_over_sb3_td3": (ours["env_steps_per_cpu_s"] / sb3["env_steps_per_cpu_s"]) if ours and sb3 else None,
           "load_average_1min": os.getloadavg()[0]}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
