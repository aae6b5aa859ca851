"""Policies on the environment's spaces behind the controller protocol, so that any agent trained on
``cotwin/Microgrid-v0`` is scored exactly like cotwin's own under ``simulate`` and ``compare``.

:class:`EnvPolicy` is the one adapter: each slot it builds the environment's observation from the
controller's ``(Observation, Forecast)`` with the task of ``twin/tasks.py`` (the same functions the
environment calls), asks the policy for an action on the environment's action space and maps it to
setpoints with the task's action map. cotwin's learned supervisors (``controllers/drl.py``) are
:class:`EnvPolicy` with their own actor; outside policies come as

- ``module:callable``: a callable ``obs -> action`` (numpy arrays of the env's observation and action
  shapes); an attribute ``env_options`` (dict of task options) on it, if present, says which task it
  was trained on (default: the environment's defaults);
- a Stable-Baselines3 ``.zip`` (any algorithm; its class is read from the file), acting with
  ``predict(obs, deterministic=True)``;
- a TorchScript file (``.pt``, ``.ts``, ``.jit``): a module called on the observation tensor;
- a cotwin checkpoint folder (``config.json`` + ``actor.pt``).

A ``.zip`` or TorchScript file takes its task options from a JSON file beside it, ``<file>.env.json``,
when there is one. The registry (``controllers/registry.py``) turns any such spec given as a controller
name into an :class:`OutsidePolicy`, so every command that takes ``--controller`` takes it too.
"""

from __future__ import annotations

import importlib
import json
import re
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from twin.forecast import Forecast
from twin.interface import Observation, Setpoints
from twin.tasks import Context, TaskConfig, make_task

from .base import Controller

__all__ = ["EnvPolicy", "OutsidePolicy", "load_policy", "is_policy_spec", "combo_empc", "POLICY_SUFFIXES"]

POLICY_SUFFIXES = (".zip", ".pt", ".ts", ".jit")
_CALLABLE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def combo_empc(cfg: TaskConfig):
    """The HVAC eMPC that Combo tunes (battery idle: the agent runs it), for a task config."""
    from .mpc import HvacEmpc

    w = cfg.w_c_initial
    return HvacEmpc(horizon=cfg.empc_horizon, w_e=1.0 - w, w_c=w, battery="idle", energy=cfg.empc_energy,
                    island_budget=cfg.empc_island_budget)


class EnvPolicy(Controller):
    """A policy ``obs -> action`` on the environment's spaces for the task ``task`` (a :class:`TaskConfig`,
    a dict of task options, or None for the defaults)."""

    name = "policy"
    horizon_h = 24.0

    def __init__(self, policy: Callable | None = None, task: TaskConfig | dict | None = None, empc_factory=None,
                 name: str | None = None, **_ignored):
        super().__init__()
        self.policy = policy
        self._task_cfg = task
        self._empc_factory = empc_factory
        if name:
            self.name = name

    def _config(self) -> TaskConfig:
        t = self._task_cfg
        return t if isinstance(t, TaskConfig) else TaskConfig.from_options(dict(t or {}))

    def reset(self, scenario, seed=None) -> None:
        super().reset(scenario, seed)
        cfg = self._config()
        factory = self._empc_factory or (combo_empc if cfg.task == "combo" else None)
        self.task = make_task(scenario, cfg, factory)
        self.task.reset(1, seed)
        self.horizon = self.task.horizon

    def context(self, observation: Observation, forecast: Forecast) -> Context:
        """The task's context of one building from what a controller sees."""
        return Context(np.asarray(observation.zone_temperature_c, float)[None, :], np.array([observation.soc]),
                       np.array([observation.hvac_kw]), self.task.exogenous(observation, forecast)[None, :],
                       lambda b: (observation, forecast),
                       None if observation.zone_humidity_kg_kg is None else
                       np.asarray(observation.zone_humidity_kg_kg, float)[None, :])

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        ctx = self.context(observation, forecast)
        obs = self.task.observe(ctx)[0]
        action = np.asarray(self.policy(obs), float).reshape(self.task.act_shape)
        flow, battery, dg = self.task.setpoints(action[None], ctx)
        self.diagnostics = {"action_battery": float(np.mean(self.task.actions(action[None])[0, :, 0]))}
        if self.task.cfg.task == "combo":
            self.diagnostics["w_c"] = float(self.task.w_c[0])
            for k, v in (getattr(self.task.empcs[0], "diagnostics", None) or {}).items():
                if np.ndim(v) == 0 and not isinstance(v, str):
                    self.diagnostics[f"empc_{k}"] = v
        return Setpoints(flow[0], float(battery[0]), float(dg[0]))


def is_policy_spec(spec: str) -> bool:
    """Whether a controller name is an outside policy: ``module:callable``, a policy file or a checkpoint."""
    if _CALLABLE.match(spec):
        return True
    p = Path(spec)
    return p.suffix in POLICY_SUFFIXES or (p.is_dir() and (p / "config.json").exists())


def _sidecar(path: Path) -> dict | None:
    side = path.with_name(path.name + ".env.json")
    return json.loads(side.read_text()) if side.exists() else None


def _sb3(path: Path) -> Callable:
    try:
        import stable_baselines3
    except ModuleNotFoundError:
        raise ValueError(f"policy {str(path)!r} is a Stable-Baselines3 file: install stable-baselines3 "
                         f"(pip install 'cotwin[sb3]')") from None
    with zipfile.ZipFile(path) as z:
        data = json.loads(z.read("data"))
    module = data.get("policy_class", {}).get("__module__", "")  # e.g. stable_baselines3.td3.policies
    algo = module.split(".")[1].upper() if module.startswith("stable_baselines3.") else ""
    cls = getattr(stable_baselines3, algo, None)
    if cls is None:
        raise ValueError(f"policy {str(path)!r}: cannot tell its Stable-Baselines3 algorithm "
                         f"(policy class module {module!r})")
    model = cls.load(str(path), device="cpu")

    def act(obs):
        return model.predict(obs, deterministic=True)[0]

    return act


def _torchscript(path: Path) -> Callable:
    import warnings

    import torch

    with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.x, still the portable format here
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(path), map_location="cpu")
    module.eval()

    def act(obs):
        with torch.no_grad():
            return module(torch.from_numpy(np.asarray(obs, np.float32))).numpy()

    return act


def load_policy(spec: str) -> tuple[Callable, dict | None, str]:
    """(policy obs -> action, its task options or None for the defaults, kind) of a policy spec."""
    if _CALLABLE.match(spec) and not Path(spec).exists():
        module, _, attr = spec.partition(":")
        try:
            obj = importlib.import_module(module)
        except ModuleNotFoundError as e:
            raise ValueError(f"policy {spec!r}: cannot import module {module!r} ({e})") from None
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ValueError(f"policy {spec!r}: module {module!r} has no attribute {attr!r}")
            obj = getattr(obj, part)
        if not callable(obj):
            raise ValueError(f"policy {spec!r} is not callable")
        return obj, getattr(obj, "env_options", None), "callable"
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"policy file {spec!r} does not exist")
    if path.is_dir():
        raise ValueError(f"{spec!r} is a checkpoint folder: load it with controllers.drl")
    if path.suffix == ".zip":
        return _sb3(path), _sidecar(path), "sb3"
    if path.suffix in (".pt", ".ts", ".jit"):
        return _torchscript(path), _sidecar(path), "torchscript"
    raise ValueError(f"policy {spec!r}: unknown kind (expected module:callable, {', '.join(POLICY_SUFFIXES)} "
                     f"or a checkpoint folder)")


class OutsidePolicy(EnvPolicy):
    """A policy given by a spec (see the module docstring), scored like cotwin's own agents. ``task``
    options given here win over the policy's own."""

    def __init__(self, policy: str, task: dict | None = None, name: str | None = None, **_ignored):
        self.spec = policy
        if Path(policy).is_dir():
            from .drl import LearnedSupervisor

            self._inner = LearnedSupervisor(checkpoint=policy)
            super().__init__(None, task, name=name or policy)
            return
        self._inner = None
        fn, options, self.kind = load_policy(policy)
        super().__init__(fn, {**(options or {}), **(task or {})}, name=name or policy)

    def reset(self, scenario, seed=None) -> None:
        if self._inner is not None:
            self._inner.reset(scenario, seed)
            self.scenario, self.horizon = scenario, self._inner.horizon
            return
        super().reset(scenario, seed)

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        if self._inner is not None:
            sp = self._inner.act(observation, forecast)
            self.diagnostics = self._inner.diagnostics
            return sp
        return super().act(observation, forecast)
