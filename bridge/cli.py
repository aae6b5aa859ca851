"""The ``cotwin`` command line: one entry point, one subcommand per job.

Each subcommand wraps an importable function that the tests call directly; results print as a table
for people and as one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

__all__ = ["main", "build_parser", "cmd_simulate", "cmd_scenarios"]

log = logging.getLogger("cotwin")


def _progress(desc: str, enabled: bool):
    """A tqdm progress callback (to stderr) or None."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=0, desc=desc, unit="slot", file=sys.stderr, leave=False, dynamic_ncols=True)

    def cb(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return cb, bar.close


def _controller_options(args) -> dict:
    """The controller options given on the command line (the flags of :data:`controllers.registry.OPTIONS`)."""
    from controllers.registry import OPTIONS

    return {key: getattr(args, key) for key in OPTIONS if getattr(args, key, None) is not None}


# ---------------------------------------------------------------------------------------------
def cmd_scenarios(args) -> int:
    from twin.scenario import list_scenarios, load_scenario

    rows = []
    for name, desc in list_scenarios():
        sc = load_scenario(name)
        rows.append({"name": name, "description": desc, "train_days": len(sc.train_days),
                     "test_days": len(sc.test_days), "price": sc.price.source, "weather": sc.weather.source,
                     "outages": len(sc.outages)})
    if args.json:
        print(json.dumps(rows))
        return 0
    w = max(len(r["name"]) for r in rows) + 2
    print(f"{'scenario':<{w}}{'train':>6}{'test':>6}  {'price':<15}{'weather':<19}{'outages':>8}  description")
    for r in rows:
        print(f"{r['name']:<{w}}{r['train_days']:>6}{r['test_days']:>6}  {r['price']:<15}{r['weather']:<19}"
              f"{r['outages']:>8}  {r['description']}")
    return 0


def run_simulate(scenario: str, controller: str, days: int = 1, seed: int = 0, options: dict | None = None,
                 out: str | None = None, progress: bool = False, forecast_error: str | None = None,
                 model: str | None = None):
    """Closed loop in one process; returns (trajectory, kpis). ``model``: a model file (``cotwin calibrate``)
    the model-based controllers are told instead of the plant's parameters."""
    from controllers.base import make_controller
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import simulate

    sc = load_scenario(scenario)
    if model is not None:
        sc = sc.with_model(model)
    ctrl = make_controller(controller, **(options or {}))
    cb, close = _progress(f"simulate {controller}", progress)
    try:
        traj = simulate(sc, ctrl, days=days, seed=seed, progress=cb, forecast_error=forecast_error)
    finally:
        close()
    if out:
        traj.save(out)
    return traj, compute_kpis(traj)


def cmd_simulate(args) -> int:
    from twin.kpi import format_kpi_table

    traj, kpis = run_simulate(args.scenario, args.controller, days=args.days, seed=args.seed,
                              options=_controller_options(args), out=args.out,
                              progress=not args.json and sys.stderr.isatty(), forecast_error=args.forecast_error,
                              model=args.model)
    if args.json:
        print(json.dumps({"scenario": args.scenario, "controller": args.controller, "days": args.days,
                          "seed": args.seed, "kpis": kpis, "trajectory": args.out}))
    else:
        title = (f"cotwin simulate: scenario {args.scenario}, controller {args.controller}, "
                 f"{args.days} day(s) from {traj.meta['dates'][0]}, seed {args.seed}")
        print(format_kpi_table(kpis, title))
        if args.out:
            print(f"\ntrajectory: {args.out} (+ .meta.json)")
    return 0


# ---------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cotwin", description="Digital twin of a building microgrid with MPC "
                                "and deep-RL supervisors.")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("scenarios", help="list the shipped scenarios")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_scenarios)

    s = sub.add_parser("simulate", help="closed loop in one process, print KPIs")
    s.add_argument("--scenario", default="kolkata-summer", help="shipped scenario name or path to a .toml")
    s.add_argument("--controller", default="rule", help=controller_help())
    s.add_argument("--days", type=int, default=1, help="number of test days (from the first)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--out", help="write the slot-by-slot trajectory (.csv or .parquet)")
    s.add_argument("--forecast-error", choices=["none", "low", "medium", "high"],
                   help="override the scenario's forecast error model")
    s.add_argument("--model", help="model file (cotwin calibrate) the model-based controllers and the estimator are "
                                   "told instead of the plant's parameters")
    _add_controller_args(s)
    s.set_defaults(func=cmd_simulate)

    _extend_parser(sub)
    return p


def _add_controller_args(s) -> None:
    """The controller option flags, from the registry (which controllers take each is in its help)."""
    from controllers.registry import OPTIONS, controller_entries

    for key, opt in OPTIONS.items():
        takers = [e.name for e in controller_entries().values() if key in e.options]
        s.add_argument(f"--{opt.flag}", dest=key, type=opt.type, help=f"{opt.help} ({', '.join(takers)})")


def controller_help() -> str:
    """Help text of a --controller flag: every registered controller with its summary."""
    from controllers.registry import controller_help as help_text

    return help_text()


def _extend_parser(sub) -> None:
    """Subcommands that live in other modules register themselves here."""
    import importlib

    for mod in ("bridge.commands", "bridge.learn_commands", "bridge.secure_commands", "bridge.calibrate_commands"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
            continue
        m.add_subcommands(sub, _add_controller_args)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    if os.environ.get("RUST_LOG"):  # Zenoh's own log (e.g. refused TLS handshakes, ACL decisions at trace level)
        import zenoh

        zenoh.init_log_from_env_or("error")
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        # bad input: a clear one-line error, not a traceback
        print(f"cotwin {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
