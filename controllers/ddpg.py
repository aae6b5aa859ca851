"""DDPG (Lillicrap et al., 2016) for the building-microgrid supervisors, in one file, CleanRL-style.

Read top to bottom: the hyperparameters (a dataclass, with the paper's values as the ``paper`` preset),
the actor and the critic, then :func:`train`, one linear loop, as CleanRL's ``ddpg_continuous_action.py``:
build the vector environment (``gym.make_vec("cotwin/Microgrid-v0")``, a batch of buildings stepped
together by the vectorised plant), act with exploration noise, store the transitions (the final
observation of a truncated episode from ``infos["final_obs"]``), update the critic towards
``r + gamma Q'(s', mu'(s'))`` and the actor along ``grad_a Q(s, mu(s))``, soft-update the targets; at the
end of each episode log its figures; every ``eval_every`` episodes evaluate on the validation days.
``controllers/td3.py`` is this file with the smallest diff that makes it TD3.

The observation, action map and reward are the environment's (``twin/tasks.py``, chosen by the task
options in ``Hyperparameters.task``); in the zone layout each zone's row is a transition of the shared
policy, rewarded with ``infos["agent_rewards"]``. The replay buffer and OU noise are in
``controllers/replay_buffer.py``; the run folder and the evaluation in ``controllers/runs.py``.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from twin.tasks import STATE_VERSION, TaskConfig

from .replay_buffer import OUNoise, ReplayBuffer
from .runs import (
    RunFolder,
    evaluate_actor,
    evaluate_buildings,
    make_envs,
    score,
    seed_everything,
    training_buildings,
    validation_buildings,
)

ALGORITHM = "ddpg"


@dataclass
class Hyperparameters:
    """Everything a DDPG run depends on; one seed drives numpy, torch and the environment."""

    seed: int = 1
    """Seed of the run (network initialisation, exploration, replay sampling, the environment's episodes)."""
    scenario: str = "kolkata-summer"
    """Scenario trained on (its training days; its validation days select the checkpoint)."""
    episodes: int = 1600
    """Training episodes, each one building-day of 48 slots on a random training date."""
    num_envs: int = 16
    """Buildings stepped together by the vectorised plant (episodes run in batches of this size)."""
    hidden: int = 256
    """Units of each of the two hidden layers of actor and critic."""
    norm: str = "layer"
    """Normalisation after each hidden layer: ``batch`` (the paper), ``layer`` or ``none``."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    gamma: float = 0.99
    """Discount factor per 30-minute slot."""
    tau: float = 0.005
    """Soft target update rate."""
    batch_size: int = 256
    """Mini-batch size of each update."""
    buffer_size: int = 300_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 4_000
    """Transitions gathered with uniformly random actions before learning starts."""
    updates_per_step: int = 4
    """Gradient updates per batched step (one step adds ``num_envs`` x agents transitions)."""
    noise_sigma: float = 0.35
    """Initial standard deviation of the Ornstein-Uhlenbeck exploration noise (actions in [-1, 1])."""
    noise_sigma_end: float = 0.05
    """Final noise level; it decays linearly over ``noise_decay`` of the episodes."""
    noise_decay: float = 0.7
    """Share of the episodes over which the noise decays."""
    noise_theta: float = 0.15
    """Mean reversion of the OU noise per slot."""
    validation: bool = True
    """Select the best actor on the scenario's validation days (False: keep the last actor, the paper's)."""
    eval_every: int = 160
    """Episodes between evaluations on the validation days."""
    threads: int = 1
    """torch intra-op threads (the machine is shared)."""
    buildings: str | None = None
    """Domain randomisation: ``train`` draws each episode's building from the building family's training
    members and selects the actor on its validation members (``twin/family.py``); None: the scenario's plant."""
    seasons: tuple[str, ...] = ()
    """With ``buildings="train"``: scenarios (seasons, outages) whose plant the family is drawn around, the
    members' episodes on each season's own days; selected on each season's validation days (empty: the
    scenario's season only)."""
    task: TaskConfig = field(default_factory=TaskConfig)
    """The environment's task options: observation, action map and reward (twin/tasks.py)."""

    def __post_init__(self) -> None:
        if isinstance(self.task, dict):
            self.task = TaskConfig(**self.task)
        self.seasons = tuple(self.seasons or ())
        if self.norm not in ("batch", "layer", "none"):
            raise ValueError(f"hyperparameters.norm must be batch, layer or none, got {self.norm!r}")
        for name in ("episodes", "num_envs", "hidden", "batch_size", "buffer_size", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"hyperparameters.{name} must be >= 1, got {getattr(self, name)}")


def preset(name: str, agent: str = "ddpg", **overrides) -> Hyperparameters:
    """``paper``: the paper's settings (two hidden layers of 128 with batch normalisation, Adam 1e-3,
    tau 0.001, batch 128, OU noise from 0.35, 100 episodes for DRL and 50 for Combo, one building at a
    time, the paper's state, layout and reward). ``default``: ours, measured better (docs/learning.md)."""
    combo = agent == "combo"
    if name == "paper":
        hp = Hyperparameters(
            episodes=50 if combo else 100, num_envs=1, hidden=128, norm="batch", actor_lr=1e-3, critic_lr=1e-3,
            tau=0.001, batch_size=128, buffer_size=50_000, learning_starts=128, updates_per_step=1,
            noise_sigma=0.35, noise_sigma_end=0.05, noise_decay=1.0, validation=False, eval_every=10_000,
            task=TaskConfig(task="combo" if combo else "pure", layout="zone", features="paper", reward="paper",
                            w_c_mode="increment", battery_mode="power", soc_shaping=False,
                            shared_battery_noise=False))
    elif name == "default":
        hp = Hyperparameters(task=TaskConfig(task="combo" if combo else "pure"))
        if combo:  # an eMPC solve per step: fewer, cheaper episodes
            hp = dataclasses.replace(hp, episodes=320, num_envs=8, updates_per_step=2, learning_starts=1_500,
                                     eval_every=80)
    else:
        raise ValueError(f"preset must be 'paper' or 'default', got {name!r}")
    task_over = {k[5:]: overrides.pop(k) for k in list(overrides) if k.startswith("task_")}
    if task_over:
        hp = dataclasses.replace(hp, task=dataclasses.replace(hp.task, **task_over))
    return dataclasses.replace(hp, **overrides)


def _mlp(inp: int, out: int, hidden: int, norm: str) -> nn.Sequential:
    def block(i):
        layers = [nn.Linear(i, hidden)]
        if norm == "batch":
            layers.append(nn.BatchNorm1d(hidden))
        elif norm == "layer":
            layers.append(nn.LayerNorm(hidden))
        return layers + [nn.ReLU()]

    return nn.Sequential(*block(inp), *block(hidden), nn.Linear(hidden, out))


class Actor(nn.Module):
    """mu(s): two hidden layers, tanh output in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, norm: str = "layer"):
        super().__init__()
        self.net = _mlp(obs_dim, act_dim, hidden, norm)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(s))


class Critic(nn.Module):
    """Q(s, a): the action enters with the state at the first layer."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, norm: str = "layer"):
        super().__init__()
        self.net = _mlp(obs_dim + act_dim, 1, hidden, norm)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, a], dim=1))


def checkpoint_config(hp: Hyperparameters, obs_dim: int, act_dim: int, agent: str) -> dict:
    return {"algorithm": ALGORITHM, "agent": agent, "obs_dim": obs_dim, "act_dim": act_dim,
            "state_version": STATE_VERSION,
            "hyperparameters": dataclasses.asdict(hp), "task": hp.task.to_dict()}


def train(hp: Hyperparameters, out: str | None = None, *, agent: str = "ddpg", progress: bool = True,
          empc_factory=None, on_eval=None, test_days: int | None = None) -> dict:
    """Train, write the run folder ``out`` (if given) and return a summary dict.

    ``on_eval(row, actor, task_config)`` is called after every validation evaluation (the benchmark uses it).
    ``test_days``: evaluate the selected actor on that many test days at the end (None: all, 0: none).
    """
    from twin.scenario import load_scenario

    seed_everything(hp.seed, hp.threads)
    rng_noise, rng_buffer, rng_explore = (np.random.default_rng(s) for s in np.random.SeedSequence(hp.seed).spawn(3))
    sc = load_scenario(hp.scenario)
    val_dates = list(sc.validation_days) if hp.validation else []
    task_cfg = dataclasses.replace(hp.task, shaping_gamma=hp.gamma)  # the shaping uses the agent's discount
    envs = make_envs(hp.scenario, hp.num_envs, task_cfg, empc_factory,
                     buildings=training_buildings(sc, hp.buildings, hp.seasons))
    val_buildings = validation_buildings(sc, hp.buildings, hp.seasons)
    obs_shape, act_shape = envs.single_observation_space.shape, envs.single_action_space.shape
    B, A = hp.num_envs, obs_shape[0] if len(obs_shape) == 2 else 1  # agents sharing the policy per building
    obs_dim, act_dim = obs_shape[-1], act_shape[-1]
    run = RunFolder(out)
    run.write_hyperparameters(dataclasses.replace(hp, task=task_cfg))
    config = checkpoint_config(dataclasses.replace(hp, task=task_cfg), obs_dim, act_dim, agent)

    actor = Actor(obs_dim, act_dim, hp.hidden, hp.norm)
    qf = Critic(obs_dim, act_dim, hp.hidden, hp.norm)
    target_actor, qf_target = copy.deepcopy(actor).eval(), copy.deepcopy(qf).eval()
    actor_opt = torch.optim.Adam(actor.parameters(), lr=hp.actor_lr)
    q_opt = torch.optim.Adam(qf.parameters(), lr=hp.critic_lr)
    rb = ReplayBuffer(obs_dim, act_dim, hp.buffer_size, rng_buffer)
    noise = OUNoise((B * A, act_dim), rng_noise, theta=hp.noise_theta, sigma=hp.noise_sigma)

    def sigma_at(episode):
        frac = min(1.0, episode / max(1.0, hp.noise_decay * hp.episodes))
        return hp.noise_sigma + frac * (hp.noise_sigma_end - hp.noise_sigma)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=hp.episodes, desc=f"train {agent}", unit="ep", file=sys.stderr, dynamic_ncols=True)
    obs, _ = envs.reset(seed=hp.seed)
    episode, env_steps, updates, eval_s = 0, 0, 0, 0.0
    best = {"score": np.inf, "state": None, "episode": None, "kpis": None}
    next_eval = hp.eval_every
    while episode < hp.episodes:
        # act: random actions first, then the actor plus OU noise
        if rb.size < hp.learning_starts:
            actions = rng_explore.uniform(-1.0, 1.0, (B * A, act_dim))
        else:
            actor.eval()
            with torch.no_grad():
                actions = actor(torch.from_numpy(obs.reshape(B * A, obs_dim))).numpy().astype(float)
            actor.train()
            noise.sigma = sigma_at(episode)
            n_t = noise()
            for j in envs.task.building_dims:  # one decision per building: one noise per building
                n_t[:, j] = np.repeat(n_t[::A, j], A)
            actions = np.clip(actions + n_t, -1.0, 1.0)
        next_obs, _, terminations, truncations, infos = envs.step(actions.reshape((B,) + act_shape))
        real_next_obs = next_obs.copy()  # a truncated episode bootstraps from its final observation
        if "final_obs" in infos:
            real_next_obs[infos["_final_obs"]] = infos["final_obs"][infos["_final_obs"]]
        rb.add(obs.reshape(B * A, obs_dim), actions, infos["agent_rewards"].reshape(B * A),
               real_next_obs.reshape(B * A, obs_dim), np.repeat(terminations, A))
        obs = next_obs
        env_steps += B

        if "final_info" in infos:  # all buildings finish their episode together
            ep = infos["final_info"]["episode"]
            for b in range(B):
                run.episode({"episode": episode + b + 1, "env_steps": env_steps, "wall_s": run.wall_s(),
                             "return": float(ep["r"][b]), "objective_rs": float(ep["objective_rs"][b]),
                             "total_cost_rs": float(ep["total_cost_rs"][b]), "cost_rs": float(ep["cost_rs"][b]),
                             "tdis_kh": float(ep["tdis_kh"][b]), "noise_sigma": noise.sigma})
            episode += B
            noise.reset()
            if bar is not None:
                recent = [r["objective_rs"] for r in run.episodes[-50:]]
                bar.update(min(B, hp.episodes - bar.n))
                bar.set_postfix({"objective": f"{np.mean(recent):.0f} Rs",
                                 "steps/s": f"{env_steps / (run.wall_s() - eval_s):.0f}"})
            if val_dates and (episode >= next_eval or episode >= hp.episodes):
                next_eval += hp.eval_every
                t_eval = run.wall_s()
                kpis = evaluate_buildings(actor, task_cfg, val_buildings, None if hp.seasons else val_dates,
                                          seed=hp.seed, name=agent,
                                          empc_factory=empc_factory)
                s = score(kpis, task_cfg.comfort_weight_rs_per_kh)
                row = {"episode": episode, "env_steps": env_steps, "wall_s": run.wall_s(),
                       "train_s": t_eval - eval_s, "val_total_cost_rs": kpis["total_cost_rs"],
                       "val_cost_rs": kpis["cost_rs"], "val_tdis_kh": kpis["tdis_kh"], "val_score": s}
                run.evaluation(row)
                if s < best["score"]:
                    best = {"score": s, "state": copy.deepcopy(actor.state_dict()), "episode": episode, "kpis": kpis}
                if on_eval is not None:
                    on_eval(row, actor, task_cfg)
                eval_s += run.wall_s() - t_eval

        # learn
        if rb.size >= max(hp.learning_starts, hp.batch_size):
            for _ in range(hp.updates_per_step):
                s, a, r, s2, d = rb.sample(hp.batch_size)
                with torch.no_grad():
                    q_next = qf_target(s2, target_actor(s2))
                    y = r + hp.gamma * (1.0 - d) * q_next
                q_loss = F.mse_loss(qf(s, a), y)
                q_opt.zero_grad()
                q_loss.backward()
                q_opt.step()

                actor_loss = -qf(s, actor(s)).mean()
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()

                with torch.no_grad():  # soft target updates
                    for net, tgt in ((actor, target_actor), (qf, qf_target)):
                        torch._foreach_lerp_(list(tgt.parameters()), list(net.parameters()), hp.tau)
                        for bt, bn in zip(tgt.buffers(), net.buffers(), strict=True):
                            bt.copy_(bn)
                updates += 1
    if bar is not None:
        bar.close()
    envs.close()

    final_state = copy.deepcopy(actor.state_dict())
    run.save_actor(actor, config, "final")
    if best["state"] is not None:
        actor.load_state_dict(best["state"])
    actor.eval()
    run.save_actor(actor, config)
    summary = {"agent": agent, "algorithm": ALGORITHM, "seed": hp.seed, "scenario": hp.scenario,
               "episodes": episode, "env_steps": env_steps, "updates": updates, "wall_s": run.wall_s(),
               "train_s": run.wall_s() - eval_s, "eval_s": eval_s,
               "env_steps_per_s": env_steps / (run.wall_s() - eval_s),
               "selected_episode": best["episode"] or episode,
               "validation_kpis": best["kpis"],
               "validation_dates": [d.isoformat() for d in val_dates] if not hp.seasons else
               {b.name: [d.isoformat() for d in b.validation_days] for b in val_buildings}}
    if test_days is None or test_days > 0:
        dates = list(sc.test_days)[: test_days or None]
        kpis, _ = evaluate_actor(actor, task_cfg, sc, dates, seed=hp.seed, name=agent, empc_factory=empc_factory)
        summary["test_kpis"] = kpis
        summary["test_dates"] = [d.isoformat() for d in dates]
    run.write_json("summary.json", summary)
    run.close(f"{agent} ({ALGORITHM}) on {hp.scenario}, seed {hp.seed}")
    summary["actor"] = actor
    summary["final_state"] = final_state
    summary["run"] = run
    return summary
