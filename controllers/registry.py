"""The one registry of controllers and estimators.

Everything that lists, builds or describes a controller or an estimator derives from the tables below:
the command line's choices and help texts (``cotwin simulate``, ``control``, ``run``, ``replay``,
``compare``, ``train``), the launcher, and :func:`make_controller`. Adding a controller is one file that
defines it and one :class:`Entry` line in :data:`CONTROLLERS` (or, from another package, an entry point
in the group ``cotwin.controllers`` whose value is ``"module:Class"``; the entry point's name is the
controller's name).

An entry names its class by ``"module:attribute"``, so that listing the registry imports nothing and
building a controller imports only its own family (the learning family pulls in torch, the MPC family
CasADi).

Outside policies are controllers too: a name that is not registered but is a policy spec
(``module:callable``, a Stable-Baselines3 ``.zip``, a TorchScript file or a cotwin checkpoint folder,
optionally labelled ``LABEL=SPEC``) resolves to an :class:`Entry` of :class:`controllers.policy.OutsidePolicy`
(:func:`policy_entry`), scored through the environment's observation and action map exactly like the
shipped agents; so ``simulate``, ``compare``, ``run`` and ``control`` take it wherever they take a name.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib import metadata

__all__ = [
    "Entry",
    "Option",
    "CONTROLLERS",
    "ESTIMATORS",
    "OPTIONS",
    "controller_entries",
    "controller_names",
    "estimator_names",
    "trainable_names",
    "get_controller",
    "policy_entry",
    "make_controller",
    "make_estimator",
    "controller_help",
    "estimator_help",
]


@dataclass(frozen=True)
class Option:
    """A constructor option that the command line offers as a flag (``--<flag>``)."""

    flag: str
    type: type
    help: str


#: every option any shipped controller takes from the command line, by constructor keyword
OPTIONS: dict[str, Option] = {
    "horizon": Option("horizon", int, "MPC horizon [slots]"),
    "w_e": Option("w-e", float, "eMPC energy weight w_E in [0, 1]"),
    "w_c": Option("w-c", float, "eMPC comfort weight w_c in [0, 1]"),
    "checkpoint": Option("checkpoint", str, "learning controller checkpoint folder (default: the shipped one)"),
    "observer": Option("observer", str, "offset-free disturbance without an estimator: gain (integrator) or kalman"),
    "back_off_k": Option("back-off", float, "MPC comfort band tightened at both edges [K]"),
    "solver": Option("solver", str, "MPC solver: piqp (default), osqp, proxqp, qpoases, daqp, hpipm, fatrop "
                                    "(QP plugins of CasADi) or ipopt (the exact problem)"),
}


@dataclass(frozen=True)
class Entry:
    """One controller or estimator: its name, where its class is, one line of help, what it accepts."""

    name: str
    target: str
    """``"module:attribute"`` of the class (or factory) that builds it."""
    summary: str
    """One line for help texts and tables."""
    options: tuple[str, ...] = ()
    """Keys of :data:`OPTIONS` it accepts from the command line."""
    trainable: str | None = None
    """For learning agents: ``"<algorithm module>:<task>"`` that ``cotwin train`` trains (the task's fields
    that differ from the preset follow after a ``;`` as ``key=value``)."""
    in_compare: bool = True
    """Whether ``cotwin compare`` runs it by default."""
    defaults: tuple[tuple[str, object], ...] = ()
    """Constructor keywords the entry always passes (an outside policy's spec and label)."""

    def load(self):
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


_MPC = ("horizon", "solver", "observer", "back_off_k")
_EMPC = ("horizon", "w_e", "w_c", "solver", "observer", "back_off_k")

CONTROLLERS: dict[str, Entry] = {e.name: e for e in (
    Entry("rule", "controllers.rule:RuleBasedController", "rule-based baseline: thermostat, price-driven battery"),
    Entry("empc", "controllers.mpc:HvacEmpc", "the paper's HVAC economic MPC, fixed weights, rule battery", _EMPC),
    Entry("empc-priced", "controllers.mpc:PricedHvacEmpc", "HVAC eMPC with a price-weighted energy term", _EMPC,
          in_compare=False),
    Entry("mpc", "controllers.mpc:IntegratedMpc", "integrated economic MPC of HVAC and microgrid (scenario 1)", _MPC),
    Entry("oracle", "controllers.mpc:Oracle", "perfect-foresight optimum over the whole run (the yardstick)"),
    Entry("combo", "controllers.drl:ComboController", "DDPG tunes the eMPC's weights and runs the battery (scenario 2)",
          ("checkpoint",), trainable="ddpg:combo"),
    Entry("combo-priced", "controllers.drl:ComboPricedController", "Combo on the eMPC with priced energy",
          ("checkpoint",), trainable="ddpg:combo;empc_energy=priced", in_compare=False),
    Entry("ddpg", "controllers.drl:DdpgController", "pure DDPG: battery and zone airflows (scenario 3)",
          ("checkpoint",), trainable="ddpg:pure"),
    Entry("td3", "controllers.drl:Td3Controller", "pure TD3: battery and zone airflows", ("checkpoint",),
          trainable="td3:pure"),
    Entry("excite", "controllers.excite:ExcitationController",
          "rule controller with a random airflow while unoccupied (an identification experiment)", in_compare=False),
)}

ESTIMATORS: dict[str, Entry] = {e.name: e for e in (
    Entry("kalman", "controllers.estimator:ZoneEstimator",
          "Kalman filter of zone temperatures, unmeasured gains and SOC"),
    Entry("passthrough", "controllers.estimator:PassThroughEstimator",
          "the readings as the estimate (missing ones hold their last value)"),
)}


def controller_entries() -> dict[str, Entry]:
    """The shipped controllers plus those other installed packages declare under the entry-point group
    ``cotwin.controllers``."""
    out = dict(CONTROLLERS)
    for ep in metadata.entry_points(group="cotwin.controllers"):
        out.setdefault(ep.name, Entry(ep.name, ep.value, f"from {ep.value}"))
    return out


def controller_names() -> list[str]:
    return list(controller_entries())


def estimator_names() -> list[str]:
    return list(ESTIMATORS)


def trainable_names() -> list[str]:
    return [name for name, e in controller_entries().items() if e.trainable]


def policy_entry(name: str) -> Entry | None:
    """The entry of an outside policy ``[LABEL=]SPEC`` (see the module docstring), or None if ``name`` is
    not a policy spec."""
    from .policy import is_policy_spec

    label, sep, spec = name.partition("=")
    if not sep:
        label, spec = name, name
    if not (label and spec and is_policy_spec(spec)):
        return None
    return Entry(label, "controllers.policy:OutsidePolicy", f"outside policy {spec}",
                 defaults=(("policy", spec), ("name", label)))


def get_controller(name: str) -> Entry:
    entries = controller_entries()
    if name in entries:
        return entries[name]
    entry = policy_entry(name)
    if entry is None:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(entries)}; or an outside policy: "
                         f"module:callable, a Stable-Baselines3 .zip, a TorchScript file or a checkpoint folder")
    return entry


def controller_label(name: str) -> str:
    """The name a controller is listed under: its registered name, or an outside policy's label."""
    return get_controller(name).name


def make_controller(name: str, **options):
    """Build a controller by name with its options (``cotwin simulate --controller NAME``)."""
    entry = get_controller(name)
    return entry.load()(**{**dict(entry.defaults), **options})


def make_estimator(name: str, scenario, **options):
    """Build an estimator by name for a scenario."""
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; known: {', '.join(ESTIMATORS)}")
    est = ESTIMATORS[name].load()(scenario, **options)
    est.name = name
    return est


def _help(entries: dict[str, Entry]) -> str:
    return "; ".join(f"{e.name}: {e.summary}" for e in entries.values())


def controller_help() -> str:
    """One help text listing every controller with its summary."""
    return _help(controller_entries())


def estimator_help() -> str:
    return _help(ESTIMATORS)
