"""What DDPG and TD3 share around the training loop: the training environment, the closed-loop
evaluation of an actor, the score it is selected by, and the run folder (hyperparameters, episode CSV,
training curve, checkpoint).

Model selection uses the scenario's *validation* days (``[days] validation``: held out of the training
days); the test days are only ever used to report the selected checkpoint.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, is_dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["make_envs", "evaluate_actor", "evaluate_buildings", "training_buildings", "validation_buildings",
           "RunFolder", "score",
           "seed_everything"]

#: the environment id the trainers learn through (its ``scenario`` option selects the scenario)
ENV_ID = "cotwin/Microgrid-v0"


def make_envs(scenario: str, num_envs: int, task, empc_factory=None, split: str = "train", buildings=None):
    """The vector environment a trainer learns through: ``gym.make_vec`` of the registered id with the
    task's options (the buildings stepped together by the batched plant); ``buildings``: the environment's
    domain randomisation option (a building family's split, ``twin/env.py``)."""
    import gymnasium as gym

    import twin.env  # noqa: F401  (registers the ids)

    if task.task == "combo" and empc_factory is None:
        from .policy import combo_empc

        empc_factory = combo_empc
    extra = {"empc_factory": empc_factory} if empc_factory is not None else {}
    if buildings is not None:
        extra["buildings"] = buildings
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", scenario=scenario,
                        split=split, **extra, **task.to_dict())


def seed_everything(seed: int, threads: int) -> None:
    """One thread and deterministic kernels, torch's generator seeded: the same seed gives the same run
    bit for bit on one machine (numpy's generators are seeded by the caller)."""
    torch.set_num_threads(threads)
    if not torch.are_deterministic_algorithms_enabled():
        torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)


def score(kpis: dict, comfort_weight_rs_per_kh: float) -> float:
    """The figure checkpoints are ranked by: total cost + W * tdis (lower is better). [Rs]"""
    return float(kpis["total_cost_rs"] + comfort_weight_rs_per_kh * kpis["tdis_kh"])


def evaluate_actor(actor, task_cfg, scenario, dates, *, seed: int = 0, name: str = "ddpg", empc_factory=None):
    """Closed-loop KPIs of ``actor`` on consecutive ``dates`` (the same loop as ``cotwin simulate``)."""
    from twin.kpi import compute_kpis
    from twin.sim import simulate

    from .drl import LearnedSupervisor

    ctrl = LearnedSupervisor(actor=actor, task=task_cfg, empc_factory=empc_factory)
    ctrl.name = name
    was_training = actor.training
    traj = simulate(scenario, ctrl, dates=list(dates), seed=seed)
    actor.train(was_training)
    return compute_kpis(traj), traj


def _family_split(scenario, buildings: str | None, seasons, split: str) -> list:
    from twin.family import split_members
    from twin.scenario import load_scenario

    if buildings != "train":
        raise ValueError(f"hyperparameters.buildings must be None or 'train' (the family's training members), "
                         f"got {buildings!r}")
    plants = [load_scenario(s) if isinstance(s, str) else s for s in seasons] if seasons else [scenario]
    return [m for sc in plants for m in split_members(sc, split)]


def _seasons_need_family(seasons) -> None:
    if seasons:
        raise ValueError(f"hyperparameters.seasons {list(seasons)} needs buildings='train' (the family)")


def training_buildings(scenario, buildings: str | None, seasons=()):
    """The environment's ``buildings`` option for a trainer: None (the scenario's plant), ``"train"`` (the
    family's training members around it) or, with ``seasons`` (scenario names: summer, monsoon, winter,
    outage, ...), the family's training members around each season's plant: the same buildings, each season's
    own training days, weather, tariff and outages."""
    if buildings is None:
        _seasons_need_family(seasons)
        return None
    return buildings if not seasons else _family_split(scenario, buildings, seasons, "train")


def validation_buildings(scenario, buildings: str | None, seasons=()) -> list:
    """The buildings an actor is selected on: the scenario's plant, or with domain randomisation over the
    building family (``buildings="train"``), the family's validation members (never trained on), around
    each of ``seasons``' plants if given (each evaluated on its season's validation days)."""
    if buildings is None:
        _seasons_need_family(seasons)
        return [scenario]
    return _family_split(scenario, buildings, seasons, "validation")


def evaluate_buildings(actor, task_cfg, scenarios, dates=None, *, seed: int = 0, name: str = "ddpg",
                       empc_factory=None):
    """The KPIs of :func:`evaluate_actor` on ``dates`` (None: each scenario's own validation days) averaged
    over ``scenarios`` (the buildings an actor is selected on); one scenario: its KPIs."""
    runs = [evaluate_actor(actor, task_cfg, sc, list(sc.validation_days) if dates is None else dates, seed=seed,
                           name=name, empc_factory=empc_factory)[0] for sc in scenarios]
    if len(runs) == 1:
        return runs[0]
    return {k: (float(np.mean([r[k] for r in runs])) if isinstance(v, (int, float)) and not isinstance(v, bool)
                else v) for k, v in runs[0].items()}


def _plain(obj):
    if is_dataclass(obj):
        return asdict(obj)
    return obj


class RunFolder:
    """A training run's folder: ``hyperparameters.json``, ``episodes.csv``, ``evaluations.csv``,
    ``training_curve.png``, and the checkpoint (``actor.pt``, ``config.json``; the best-on-validation
    actor in ``best/``)."""

    EPISODE_FIELDS = ("episode", "env_steps", "wall_s", "return", "objective_rs", "total_cost_rs", "cost_rs",
                      "tdis_kh", "noise_sigma")
    EVAL_FIELDS = ("episode", "env_steps", "wall_s", "train_s", "val_total_cost_rs", "val_cost_rs", "val_tdis_kh",
                   "val_score")

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self.episodes: list[dict] = []
        self.evaluations: list[dict] = []
        self.t0 = time.perf_counter()
        if self.path:
            self.path.mkdir(parents=True, exist_ok=True)

    def wall_s(self) -> float:
        return time.perf_counter() - self.t0

    def write_hyperparameters(self, hp) -> None:
        if self.path:
            (self.path / "hyperparameters.json").write_text(json.dumps(_plain(hp), indent=2))

    def episode(self, row: dict) -> None:
        self.episodes.append(row)
        self._append("episodes.csv", self.EPISODE_FIELDS, row, len(self.episodes) == 1)

    def evaluation(self, row: dict) -> None:
        self.evaluations.append(row)
        self._append("evaluations.csv", self.EVAL_FIELDS, row, len(self.evaluations) == 1)

    def _append(self, name: str, fields, row: dict, first: bool) -> None:
        """CSV rows are written as they come, so a running training can be watched."""
        if not self.path:
            return
        with open(self.path / name, "w" if first else "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
            if first:
                w.writeheader()
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})

    def save_actor(self, actor, config: dict, sub: str = "") -> Path | None:
        if not self.path:
            return None
        d = self.path / sub if sub else self.path
        d.mkdir(parents=True, exist_ok=True)
        torch.save(actor.state_dict(), d / "actor.pt")
        (d / "config.json").write_text(json.dumps(config, indent=2))
        return d

    def write_json(self, name: str, data: dict) -> None:
        if self.path:
            (self.path / name).write_text(json.dumps(data, indent=2))

    def close(self, title: str = "") -> None:
        """Write the training curve (the CSVs are already written)."""
        if self.path:
            self.plot(title)

    def plot(self, title: str = "") -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        if not self.episodes:
            return
        ep = np.array([r["episode"] for r in self.episodes])
        ret = np.array([r["return"] for r in self.episodes])
        k = max(1, min(50, len(ret) // 10))
        smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
        fig, axes = plt.subplots(1, 2 if self.evaluations else 1, figsize=(11 if self.evaluations else 6, 3.6),
                                 squeeze=False)
        ax = axes[0, 0]
        ax.plot(ep, ret, ".", ms=2, alpha=0.3, label="episode return")
        ax.plot(ep[k - 1:], smooth, "-", lw=1.5, label=f"mean of {k}")
        ax.set_xlabel("episode (building-day)")
        ax.set_ylabel("return (the environment's reward)")
        ax.legend(loc="lower right", fontsize=8)
        ax.grid(alpha=0.3)
        if self.evaluations:
            ax = axes[0, 1]
            e = np.array([r["episode"] for r in self.evaluations])
            ax.plot(e, [r["val_total_cost_rs"] for r in self.evaluations], "o-", ms=3, label="total cost [Rs]")
            ax.set_xlabel("episode")
            ax.set_ylabel("validation total cost [Rs]")
            ax2 = ax.twinx()
            ax2.plot(e, [r["val_tdis_kh"] for r in self.evaluations], "s-", ms=3, color="tab:red",
                     label="tdis [K h]")
            ax2.set_ylabel("validation tdis [K h]", color="tab:red")
            ax.grid(alpha=0.3)
            ax.set_title("validation days (held out of training)", fontsize=9)
        if title:
            fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(self.path / "training_curve.png", dpi=110)
        plt.close(fig)


#: KPIs a shipped checkpoint's test compares with what is recorded beside it
CHECKED_KPIS = ("cost_rs", "total_cost_rs", "tdis_kh", "hvac_energy_kwh", "temperature_mean_c", "paper_rmse_k",
                "battery_throughput_kwh")


def record_checkpoint_kpis(folder: str | Path, agent: str, scenario: str = "kolkata-summer", check_days: int = 2,
                           seed: int = 0, extra: dict | None = None) -> dict:
    """Evaluate the checkpoint in ``folder`` as controller ``agent`` and write ``kpis.json`` beside it: the
    KPIs on the first ``check_days`` test days (which the tests re-check), on the validation days (what
    design choices are made on) and on all test days (the final figures the docs quote), and the SHA-256
    of ``actor.pt`` (a retraining with the same seed on the same machine gives the same file)."""
    import hashlib

    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import simulate

    from .base import make_controller

    folder = Path(folder)
    sc = load_scenario(scenario)
    out = {"agent": agent, "scenario": scenario, "seed": seed, "checked_kpis": list(CHECKED_KPIS),
           "actor_sha256": hashlib.sha256((folder / "actor.pt").read_bytes()).hexdigest()}
    runs = [("check", list(sc.test_days)[:check_days]), ("validation", list(sc.validation_days)),
            ("test", list(sc.test_days))]
    for key, dates in runs:
        if not dates:
            continue
        traj = simulate(sc, make_controller(agent, checkpoint=str(folder)), dates=dates, seed=seed)
        k = compute_kpis(traj)
        out[key] = {"dates": [d.isoformat() for d in dates], "kpis": k}
    if extra:
        out.update(extra)
    (folder / "kpis.json").write_text(json.dumps(out, indent=2))
    return out


SHIPPED_FILES = ("actor.pt", "config.json", "hyperparameters.json", "training_curve.png", "episodes.csv",
                 "evaluations.csv")


def ship_checkpoint(run_dir: str | Path, agent: str, scenario: str, summary: dict | None = None,
                    dest: str | Path | None = None) -> Path:
    """Copy a run's selected checkpoint into ``controllers/checkpoints/<scenario>/<agent>/`` (or ``dest``)
    with its training record, and write the KPIs it evaluates to beside it (:func:`record_checkpoint_kpis`)."""
    import shutil

    from .drl import CHECKPOINTS

    src = Path(run_dir)
    dst = Path(dest) if dest else CHECKPOINTS / scenario / agent
    dst.mkdir(parents=True, exist_ok=True)
    for name in SHIPPED_FILES:
        if (src / name).exists():
            shutil.copy2(src / name, dst / name)
    extra = {}
    if summary:
        extra["training"] = {k: summary.get(k) for k in ("seed", "episodes", "env_steps", "updates", "train_s",
                                                         "env_steps_per_s", "selected_episode", "validation_dates")}
        if summary.get("validation_kpis"):
            for k in ("total_cost_rs", "cost_rs", "tdis_kh"):
                extra["training"][f"validation_{k}"] = summary["validation_kpis"][k]
    record_checkpoint_kpis(dst, agent, scenario, extra=extra)
    return dst


def agent_task(agent: str) -> tuple[str, str, dict]:
    """(algorithm module, task, task fields that differ from the preset) of a trainable agent, from its
    registry entry (:data:`controllers.registry.CONTROLLERS`, ``trainable``)."""
    from .registry import controller_entries, trainable_names

    entry = controller_entries().get(agent)
    if entry is None or not entry.trainable:
        raise ValueError(f"agent must be one of {', '.join(trainable_names())}, got {agent!r}")
    spec, _, extra = entry.trainable.partition(";")
    module, _, task = spec.partition(":")
    fields = {}
    for item in filter(None, extra.split(",")):
        key, _, value = item.partition("=")
        fields[key.strip()] = value.strip()
    return module, task, fields


def outage_reserve_default(scenario) -> bool:
    """The default of the task's ``outage_reserve`` for training on ``scenario`` (a name, a path or a
    :class:`twin.scenario.Scenario`): on when the scenario has outages and announces them, else off (the
    task every agent trained on a scenario without outages has)."""
    from twin.scenario import Scenario, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    return bool(sc.outages) and bool(sc.forecast.outages_announced)


def outage_task_defaults(agent: str, scenarios) -> dict:
    """The task options a trainer defaults to where any of ``scenarios`` announces outages: the outage reserve
    (every agent); for the Combos also the outage's length in the observation (``outage_features``) and the
    eMPC's island budget (``empc_island_budget``), and for Combo on the priced eMPC the islanded HVAC held to
    the battery's power (``outage_hvac_cap="power"``). Each was chosen on kolkata-outage's validation days
    (docs/learning.md); for DDPG and TD3 neither the outage's length nor either cap scored lower there.
    Elsewhere none: the task of every agent trained without outages."""
    if not any(outage_reserve_default(s) for s in scenarios):
        return {}
    if agent_task(agent)[1] != "combo":
        return {"task_outage_reserve": True, "task_outage_features": False}
    return {"task_outage_reserve": True, "task_outage_features": True, "task_empc_island_budget": True,
            "task_outage_hvac_cap": "power" if agent == "combo-priced" else "none"}


def run_train(agent: str = "ddpg", scenario: str = "kolkata-summer", episodes: int | None = None, seed: int = 1,
              out: str | None = None, preset: str = "default", algo: str | None = None, progress: bool = False,
              test_days: int | None = None, empc_factory=None, on_eval=None, **overrides) -> dict:
    """Train ``agent`` (ddpg, td3, combo or combo-priced) and write the run folder ``out``; returns the summary
    dict (with the trained ``actor``). ``overrides``: hyperparameters by name, task fields as ``task_<name>``
    (they win over the agent's own task fields; the outage options default to :func:`outage_task_defaults`)."""
    import importlib

    module, task, task_fields = agent_task(agent)
    if algo is not None:
        if algo not in ("ddpg", "td3"):
            raise ValueError(f"algo must be ddpg or td3, got {algo!r}")
        module = algo
    alg = importlib.import_module(f"{__package__}.{module}")
    over = {f"task_{k}": v for k, v in task_fields.items()}
    over.update(outage_task_defaults(agent, (scenario, *(overrides.get("seasons") or ()))))
    over.update({k: v for k, v in overrides.items() if v is not None})
    if episodes is not None:
        over["episodes"] = episodes
    hp = alg.preset(preset, "combo" if task == "combo" else agent, seed=seed, scenario=scenario, **over)
    return alg.train(hp, out, agent=agent, progress=progress, empc_factory=empc_factory, test_days=test_days,
                     on_eval=on_eval)
