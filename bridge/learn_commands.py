"""``cotwin train`` and ``cotwin compare``: thin command lines over :func:`controllers.runs.run_train` and
:func:`controllers.evaluate.run_compare`.

Results print as tables for people and as one JSON object with ``--json``; progress bars go to stderr.
"""

from __future__ import annotations

import json
import logging
import sys

from controllers.evaluate import default_compare, format_paper_table, plot_front, public_result, run_compare, run_front
from controllers.registry import controller_help, trainable_names

__all__ = ["add_subcommands", "cmd_train", "cmd_compare"]

log = logging.getLogger("cotwin.learn")


def _summary_public(s: dict) -> dict:
    return {k: v for k, v in s.items() if k not in ("actor", "final_state", "run")}


def cmd_train(args) -> int:
    over = {"num_envs": args.num_envs, "task_layout": args.layout, "task_features": args.features,
            "task_reward": args.reward, "task_comfort_weight_rs_per_kh": args.comfort_weight,
            "validation": False if args.no_validation else None, "buildings": args.buildings,
            "seasons": tuple(filter(None, args.seasons.split(","))) if args.seasons else None}
    from controllers.runs import run_train  # torch: imported by the training command only, not by every process

    s = run_train(args.agent, args.scenario, args.episodes, args.seed, args.out, args.preset, args.algo,
                  progress=not args.json, test_days=args.test_days, **over)
    pub = _summary_public(s)
    if args.ship:
        if not args.out:
            raise ValueError("--ship needs --out (the run folder to ship from)")
        from controllers.drl import CHECKPOINTS
        from controllers.runs import ship_checkpoint

        # the family-trained ones apart; over several seasons, apart again
        dest = (CHECKPOINTS / ("family-seasons" if args.seasons else "family") / args.agent) if args.buildings \
            else None
        pub["shipped"] = str(ship_checkpoint(args.out, args.agent, args.scenario, pub, dest=dest))
    if args.json:
        print(json.dumps(pub, default=str))
        return 0
    from twin.kpi import format_kpi_table

    print(f"cotwin train: {args.agent} ({s['algorithm']}, preset {args.preset}) on {args.scenario}, seed {args.seed}: "
          f"{s['episodes']} episodes, {s['env_steps']} env steps, {s['updates']} updates in {s['wall_s']:.1f} s "
          f"({s['env_steps_per_s']:.0f} env steps/s); selected episode {s['selected_episode']}")
    runs = {}
    if s.get("validation_kpis"):
        runs["validation"] = s["validation_kpis"]
    if s.get("test_kpis"):
        runs["test"] = s["test_kpis"]
    if runs:
        print(format_kpi_table(runs, "KPIs of the selected actor"))
    if args.out:
        print(f"\nrun folder: {args.out}")
    if pub.get("shipped"):
        print(f"shipped to {pub['shipped']} (with kpis.json)")
    return 0


def cmd_compare(args) -> int:
    from twin.kpi import format_kpi_table

    options: dict[str, dict] = {}
    for item in args.checkpoint or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--checkpoint takes NAME=FOLDER, got {item!r}")
        options.setdefault(name, {})["checkpoint"] = path
    if args.front:
        return _front(args)
    if args.family:
        return _family(args, options)
    res = run_compare(args.scenario, args.controllers, days=args.days, seed=args.seed, out=args.out,
                      progress=not args.json and sys.stderr.isatty(), options=options, split=args.split,
                      model=args.model)
    if args.json:
        print(json.dumps(public_result(res), default=str))
        return 0 if res["kpis"] else 1
    d = res["dates"]
    print(format_paper_table(res["paper_table"], f"cotwin compare: scenario {args.scenario}, {len(d)} {args.split} "
                                                 f"day(s) "
                                                 f"{d[0]} to {d[-1]}, seed {args.seed}\n\nThe paper's table"))
    if res["kpis"]:
        print()
        print(format_kpi_table(res["kpis"], "Twin KPIs"))
        print()
        print("cost ratio to the oracle: " + ", ".join(
            f"{n} {r:.3f}" if r is not None else f"{n} -" for n, r in res["cost_ratio_to_oracle"].items()))
    for name, why in res["missing"].items():
        print(f"missing: {name}: {why}")
    if args.out:
        print(f"\ntables and figures: {args.out}")
    return 0 if res["kpis"] else 1


def _family(args, options: dict) -> int:
    """``cotwin compare --family N[@SEED]``: every controller on each building of the family, then the means."""
    from controllers.evaluate import run_compare_family
    from twin.family import parse_family

    n, fseed = parse_family(args.family)
    res = run_compare_family(args.scenario, n, fseed, controllers=args.controllers, days=args.days, seed=args.seed,
                             out=args.out, progress=not args.json and sys.stderr.isatty(), options=options,
                             split=args.split, model=args.model)
    if args.json:
        print(json.dumps({**res, "members": [public_result(m) for m in res["members"]]}, default=str))
        return 0 if res["mean"] else 1
    print(f"cotwin compare --family {n}@{fseed}: scenario {args.scenario}, {len(res['members'][0]['dates'])} "
          f"{args.split} day(s) per building, seed {args.seed}")
    print(f"{'building':<10}{'controller':<14}{'total cost [Rs]':>16}{'tdis [K h]':>12}")
    for i, m in enumerate(res["members"]):
        for c, k in m["kpis"].items():
            print(f"{i:<10}{c:<14}{k['total_cost_rs']:>16,.1f}{k['tdis_kh']:>12.3f}")
    for c, k in res["mean"].items():
        print(f"{'mean':<10}{c:<14}{k['total_cost_rs']:>16,.1f}{k['tdis_kh']:>12.3f}")
    return 0 if res["mean"] else 1


def _front(args) -> int:
    """``cotwin compare --front``: the cost-comfort fronts, a table, the figure (with --out)."""
    from pathlib import Path

    res = run_front(args.scenario, args.controllers, days=args.days, seed=args.seed,
                    progress=not args.json and sys.stderr.isatty())
    if args.out:
        out = Path(args.out)
        plot_front(res, out / "front.png")
        (out / "front.json").write_text(json.dumps(res, indent=2, default=str))
    if args.json:
        print(json.dumps(res, default=str))
        return 0 if res["points"] else 1
    d = res["dates"]
    print(f"cotwin compare --front: scenario {args.scenario}, {len(d)} test day(s) {d[0]} to {d[-1]}, seed {args.seed}")
    print(f"{'controller':<14}{'settings':<44}{'total cost [Rs]':>16}{'tdis [K h]':>12}{'x oracle at tdis':>18}")
    for p in sorted(res["points"], key=lambda p: (p["controller"], p["tdis_kh"])):
        r = res["ratio_at_equal_tdis"].get(p["controller"]) if p["default"] else None
        opts = ", ".join(f"{k}={v}" for k, v in p["options"].items()) or "(default)"
        print(f"{p['controller']:<14}{opts:<44}{p['total_cost_rs']:>16,.1f}{p['tdis_kh']:>12.3f}"
              f"{(f'{r:.3f}' if r else ''):>18}")
    for name, why in res["missing"].items():
        print(f"missing: {name}: {why}")
    if args.out:
        print(f"\nfigure and points: {Path(args.out) / 'front.png'}, front.json")
    return 0 if res["points"] else 1


# ---------------------------------------------------------------------------------------------


def add_subcommands(sub, add_controller_args) -> None:
    s = sub.add_parser("train", help="train a learning supervisor (ddpg, td3, combo) and write a run folder")
    s.add_argument("--agent", choices=trainable_names(), default="ddpg")
    s.add_argument("--scenario", default="kolkata-summer")
    s.add_argument("--episodes", type=int, help="training episodes (building-days); default: the preset's")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", help="run folder (hyperparameters, episodes CSV, curve PNG, checkpoint)")
    s.add_argument("--preset", choices=["default", "paper"], default="default")
    s.add_argument("--algo", choices=["ddpg", "td3"], help="algorithm for combo (default ddpg, as the paper)")
    s.add_argument("--num-envs", type=int, help="buildings stepped together")
    s.add_argument("--layout", choices=["central", "zone"], help="pure DRL: central or the paper's per-zone policy")
    s.add_argument("--features", choices=["paper", "rich"], help="state features")
    s.add_argument("--reward", choices=["paper", "env"], help="reward definition")
    s.add_argument("--comfort-weight", type=float, help="W in the env reward [Rs/(K h)]")
    s.add_argument("--no-validation", action="store_true",
                   help="keep the last actor instead of the best on the scenario's validation days")
    s.add_argument("--test-days", type=int, help="test days to report at the end (default all, 0 none)")
    s.add_argument("--buildings", choices=["train"],
                   help="domain randomisation: each episode on a building of the family's training members, the "
                        "actor selected on its validation members (twin/family.py); --ship then writes "
                        "controllers/checkpoints/family/<agent>/")
    s.add_argument("--seasons", metavar="S1,S2,...",
                   help="with --buildings train: draw the family around each of these scenarios' plants too "
                        "(e.g. kolkata-summer,kolkata-monsoon,kolkata-winter,kolkata-outage): episodes on each "
                        "season's training days, selection on each one's validation days; --ship writes "
                        "controllers/checkpoints/family-seasons/<agent>/")
    s.add_argument("--ship", action="store_true",
                   help="copy the selected checkpoint into controllers/checkpoints/<scenario>/<agent>/ with its KPIs")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("compare", help="every controller on the same test days: the paper's table, KPIs, figures")
    s.add_argument("--scenario", default="kolkata-summer")
    s.add_argument("--controllers", default=default_compare(), help=f"comma-separated; {controller_help()}")
    s.add_argument("--days", type=int, help="number of days of the split (default all)")
    s.add_argument("--split", choices=["test", "validation"], default="test",
                   help="test: the final figures; validation: the days design choices are made on")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--out", help="folder for the tables (Markdown, CSV) and figures (PNG)")
    s.add_argument("--checkpoint", action="append", metavar="NAME=FOLDER",
                   help="use this checkpoint folder for controller NAME (repeatable; default: the shipped ones)")
    s.add_argument("--model", help="model file (cotwin calibrate) the model-based controllers are told instead of "
                                   "the plant's parameters")
    s.add_argument("--family", metavar="N[@SEED]",
                   help="run on N buildings of the seeded building family around the scenario's plant, then the means")
    s.add_argument("--front", action="store_true",
                   help="cost-comfort fronts: sweep each tunable controller's comfort setting (and the MPC's "
                        "back-off); total cost against tdis, the oracle's front as the boundary (front.png)")
    s.set_defaults(func=cmd_compare)
