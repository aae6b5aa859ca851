"""The learning supervisors as controllers: ``ddpg`` and ``td3`` (pure DRL, the paper's scenario 3) and
``combo`` (DDPG tunes the HVAC eMPC's weights and runs the battery, scenario 2), whose shipped checkpoint
tunes the paper's kWh eMPC; ``combo-priced`` is the same with the eMPC's energy term priced.

Each loads a checkpoint folder - ``actor.pt`` (a torch state dict) and ``config.json`` (algorithm,
hyperparameters and the task: the environment's options it was trained on) - and acts with the actor,
deterministically (no exploration noise), through :class:`controllers.policy.EnvPolicy`: the observation
the environment would give, the action map the environment applies (``twin/tasks.py``). Without
``checkpoint=`` the one shipped for the scenario in ``controllers/checkpoints/<scenario>/<agent>/`` is
used, falling back to the default scenario's (with a log line) when none was trained for it.
"""

from __future__ import annotations

import importlib
import json
import logging
from pathlib import Path

import numpy as np
import torch

from twin.tasks import STATE_VERSION, TaskConfig

from .policy import EnvPolicy

__all__ = ["LearnedSupervisor", "DdpgController", "Td3Controller", "ComboController", "ComboPricedController",
           "CHECKPOINTS", "load_actor", "shipped_checkpoint", "actor_policy"]

log = logging.getLogger(__name__)

CHECKPOINTS = Path(__file__).parent / "checkpoints"
DEFAULT_SCENARIO = "kolkata-summer"


def shipped_checkpoint(agent: str, scenario: str = DEFAULT_SCENARIO) -> Path:
    """The shipped checkpoint folder of ``agent`` for ``scenario`` (else the default scenario's)."""
    path = CHECKPOINTS / scenario / agent
    if (path / "actor.pt").exists():
        return path
    fallback = CHECKPOINTS / DEFAULT_SCENARIO / agent
    if scenario != DEFAULT_SCENARIO:
        log.info("no %s checkpoint for scenario %r; using the %s one", agent, scenario, DEFAULT_SCENARIO)
    return fallback


def load_actor(folder: str | Path):
    """(actor module in eval mode, config dict) of a checkpoint folder."""
    folder = Path(folder)
    cfg_path, w_path = folder / "config.json", folder / "actor.pt"
    if not cfg_path.exists() or not w_path.exists():
        raise FileNotFoundError(f"checkpoint folder {str(folder)!r} must hold config.json and actor.pt")
    cfg = json.loads(cfg_path.read_text())
    if cfg.get("state_version") != STATE_VERSION:
        raise ValueError(f"checkpoint {str(folder)!r} was trained on state version {cfg.get('state_version')}, "
                         f"this code defines version {STATE_VERSION}: retrain it (cotwin train)")
    algo = importlib.import_module(f"controllers.{cfg['algorithm']}")
    hp = cfg["hyperparameters"]
    actor = algo.Actor(cfg["obs_dim"], cfg["act_dim"], hp["hidden"], hp["norm"])
    actor.load_state_dict(torch.load(w_path, map_location="cpu", weights_only=True))
    actor.eval()
    return actor, cfg


def actor_policy(actor):
    """``obs -> action`` of a torch actor on the environment's spaces: the rows of a shared per-zone
    observation (n, d) are a batch for the actor; a building's (d,) a batch of one."""

    def act(obs):
        x = torch.from_numpy(np.asarray(obs, np.float32))
        with torch.no_grad():
            return actor(x.reshape(-1, x.shape[-1])).numpy()

    return act


class LearnedSupervisor(EnvPolicy):
    """A trained actor behind the controller protocol."""

    name = "learned"
    agent = "ddpg"

    def __init__(self, checkpoint: str | None = None, actor=None, task: TaskConfig | dict | None = None,
                 empc_factory=None, **_ignored):
        super().__init__(None, task, empc_factory)
        self.checkpoint = checkpoint
        self._actor = actor

    def reset(self, scenario, seed=None) -> None:
        if self._actor is None:  # the checkpoint's (the shipped one depends on the scenario)
            folder = Path(self.checkpoint) if self.checkpoint else shipped_checkpoint(self.agent, scenario.name)
            self.actor, cfg = load_actor(folder)
            self._task_cfg = cfg["task"]
        else:
            self.actor = self._actor
        self.actor.eval()
        self.policy = actor_policy(self.actor)
        super().reset(scenario, seed)


class DdpgController(LearnedSupervisor):
    """Pure DRL by DDPG: battery power and zone airflows from the actor (scenario 3)."""

    name = "ddpg"
    agent = "ddpg"


class Td3Controller(LearnedSupervisor):
    """Pure DRL by TD3: battery power and zone airflows from the actor (scenario 3)."""

    name = "td3"
    agent = "td3"


class ComboController(LearnedSupervisor):
    """Combo: the actor sets the battery power and the eMPC's comfort weight w_c each slot; the HVAC eMPC
    computes the airflows with those weights (scenario 2)."""

    name = "combo"
    agent = "combo"


class ComboPricedController(LearnedSupervisor):
    """Combo on the eMPC with its energy term priced (task ``empc_energy="priced"``, an extension of the
    paper's Combo, whose eMPC minimises kWh): the shipped ``combo-priced`` checkpoint. The eMPC's energy
    term is whatever the checkpoint's task records, so this class differs from ``combo`` only by name."""

    name = "combo-priced"
    agent = "combo-priced"
