"""How fast the default learning supervisor trains, and how long it takes to reach the issue's target.

The target (issue 4): on the scenario's test days, a cost within 10 % of the integrated MPC's at no more
thermal discomfort (tdis). The MPC is run on the test days first (unless ``--mpc-cost-rs`` and
``--mpc-tdis-kh`` are given); then the default agent trains with the default preset and, at every
validation evaluation, the current actor is also run on the test days - for this measurement only: the
shipped checkpoint is selected on validation days, never on test days. Evaluation time is excluded from
the training time. Prints a readable table, then one JSON line with unit-named keys.

    python benchmarks/bench_train.py [--agent ddpg] [--seed 1] [--episodes N] [--eval-every K]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agent", default="ddpg", choices=["ddpg", "td3", "combo"])
    ap.add_argument("--scenario", default="kolkata-summer")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--episodes", type=int, help="default: the preset's")
    ap.add_argument("--eval-every", type=int, help="episodes between evaluations (default: the preset's)")
    ap.add_argument("--mpc-cost-rs", type=float, help="the MPC's test cost, if already known [Rs]")
    ap.add_argument("--mpc-tdis-kh", type=float, help="the MPC's test tdis, if already known [K h]")
    ap.add_argument("--reference", default="mpc", help="controller that sets the target (default mpc)")
    ap.add_argument("--out", help="run folder of the training")
    args = ap.parse_args(argv)

    from controllers.evaluate import run_compare
    from controllers.runs import evaluate_actor, run_train
    from twin.scenario import load_scenario

    sc = load_scenario(args.scenario)
    test_dates = list(sc.test_days)
    ref = {"name": args.reference, "cost_rs": args.mpc_cost_rs, "tdis_kh": args.mpc_tdis_kh, "wall_s": None}
    if ref["cost_rs"] is None or ref["tdis_kh"] is None:
        t0 = time.perf_counter()
        res = run_compare(args.scenario, [args.reference], dates=test_dates)
        if args.reference in res["kpis"]:
            k = res["kpis"][args.reference]
            ref.update(cost_rs=k["total_cost_rs"], tdis_kh=k["tdis_kh"], wall_s=time.perf_counter() - t0)
        else:
            print(f"no target: {args.reference} is not available ({res['missing'].get(args.reference)})",
                  file=sys.stderr)
    target_cost = None if ref["cost_rs"] is None else 1.10 * ref["cost_rs"]

    rows = []

    def on_eval(row, actor, task_cfg):
        kpis, _ = evaluate_actor(actor, task_cfg, sc, test_dates, seed=args.seed, name=args.agent)
        hit = target_cost is not None and kpis["total_cost_rs"] <= target_cost and kpis["tdis_kh"] <= ref["tdis_kh"]
        rows.append({**row, "test_cost_rs": kpis["total_cost_rs"], "test_tdis_kh": kpis["tdis_kh"],
                     "meets_target": hit})

    over = {"eval_every": args.eval_every} if args.eval_every else {}
    s = run_train(args.agent, args.scenario, args.episodes, args.seed, args.out, "default", progress=True,
                  test_days=0, on_eval=on_eval, **over)

    first = next((r for r in rows if r["meets_target"]), None)
    print(f"bench_train: {args.agent} (default preset) on {args.scenario}, seed {args.seed}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}")
    if ref["cost_rs"] is not None:
        print(f"target: cost <= 1.10 x {ref['name']} {ref['cost_rs']:.0f} Rs = {target_cost:.0f} Rs and "
              f"tdis <= {ref['tdis_kh']:.2f} K h, on {len(test_dates)} test days")
    head = f"{'episode':>8}{'env steps':>11}{'train [s]':>11}{'val cost':>10}{'val tdis':>10}" \
           f"{'test cost':>11}{'test tdis':>11}{'target':>8}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['episode']:>8}{r['env_steps']:>11}{r['train_s']:>11.1f}{r['val_total_cost_rs']:>10.0f}"
              f"{r['val_tdis_kh']:>10.2f}{r['test_cost_rs']:>11.0f}{r['test_tdis_kh']:>11.2f}"
              f"{'yes' if r['meets_target'] else 'no':>8}")
    print(f"training: {s['env_steps']} env steps with {s['updates']} updates in {s['train_s']:.1f} s "
          f"= {s['env_steps_per_s']:.0f} env steps/s (evaluations excluded: {s['eval_s']:.1f} s)")
    if first:
        print(f"target first met at episode {first['episode']}, after {first['train_s']:.1f} s of training")
    else:
        print("target not met within the run")
    out = {"agent": args.agent, "scenario": args.scenario, "seed": args.seed, "torch_threads": torch.get_num_threads(),
           "env_steps": s["env_steps"], "updates": s["updates"], "train_wall_s": s["train_s"],
           "eval_wall_s": s["eval_s"], "env_steps_per_s": s["env_steps_per_s"],
           "reference": ref["name"], "reference_cost_rs": ref["cost_rs"], "reference_tdis_kh": ref["tdis_kh"],
           "target_cost_rs": target_cost, "wall_s_to_target": first["train_s"] if first else None,
           "episodes_to_target": first["episode"] if first else None,
           "final_test_cost_rs": rows[-1]["test_cost_rs"] if rows else None,
           "final_test_tdis_kh": rows[-1]["test_tdis_kh"] if rows else None}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
