"""The Zenoh key space of cotwin, built in one place (``docs/protocol.md`` describes it for adapters).

Every key is ``cotwin/<site>/<building>/<kind>`` or, for the per-role keys,
``cotwin/<site>/<building>/<kind>/<role>``:

============================= ======== ==========================================================
kind                          type     what
============================= ======== ==========================================================
``measurement``               put      sensor readings of one slot (twin or hardware)
``forecast``                  put      weather, loads and prices over the horizon (twin)
``estimate``                  put      the estimator's state estimate with covariance
``command``                   put      the controller's setpoints for one slot
``truth``                     put      simulation ground truth (twin only)
``diagnostics/<role>``        put      counters, solve times, predicted trajectories
``alive/<role>``              token    liveliness token of each process
``config``                    query    the scenario and plant parameters (answered by the twin)
============================= ======== ==========================================================

Processes that serve a whole site rather than one building (the recorder) declare their token under
the reserved building id ``_site``: ``cotwin/<site>/_site/alive/recorder``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ROOT", "SITE_BUILDING", "KINDS", "ROLE_KINDS", "ID_PATTERN", "Keys", "KeyInfo", "parse_key", "check_id",
           "is_id", "all_keys", "site_keys"]

ROOT = "cotwin"
SITE_BUILDING = "_site"
#: most buildings a site-wide receiver (the recorder) takes when it is not told which [-]
MAX_BUILDINGS = 256
#: after SIGINT/SIGTERM, how long the recorder goes on emptying its queue before it drops the rest [s]
DRAIN_S = 2.0
#: after SIGINT/SIGTERM, how long the recorder still takes messages in (those already on their way) before it
#: takes no more and only empties its queue [s]
STOP_GRACE_S = 1.0
#: kinds whose key is exactly cotwin/<site>/<building>/<kind>
KINDS = ("measurement", "forecast", "estimate", "command", "truth", "config")
#: kinds followed by a role: cotwin/<site>/<building>/<kind>/<role>
ROLE_KINDS = ("diagnostics", "alive")

#: a site, building or role id (also the messages' schema for them): no Zenoh wildcard (``*``, ``**``, ``$*``),
#: no separator, no trailing newline (``\Z``, not ``$``)
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z"
_ID = re.compile(ID_PATTERN)


def is_id(value) -> bool:
    """Whether ``value`` is a valid site, building or role id."""
    return isinstance(value, str) and _ID.match(value) is not None


def check_id(value: str, what: str) -> str:
    """A site, building or role id: 1-64 characters of letters, digits, ``_ . -``, not starting with ``_``."""
    if not is_id(value):
        raise ValueError(f"{what} must be 1-64 letters, digits, '_', '.' or '-' (not starting with '_' or "
                         f"one of them), got {value!r}")
    return value


def all_keys(site: str | None = None) -> str:
    """Key expression matching every cotwin key (of one site if given)."""
    return f"{ROOT}/{site}/**" if site else f"{ROOT}/**"


@dataclass(frozen=True)
class Keys:
    """The keys of one building."""

    site: str
    building: str

    def __post_init__(self) -> None:
        check_id(self.site, "site")
        if self.building != SITE_BUILDING:
            check_id(self.building, "building")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.site}/{self.building}"

    def kind(self, kind: str) -> str:
        if kind not in KINDS:
            raise ValueError(f"unknown key kind {kind!r}; known: {', '.join(KINDS)}")
        return f"{self.prefix}/{kind}"

    @property
    def measurement(self) -> str:
        return f"{self.prefix}/measurement"

    @property
    def forecast(self) -> str:
        return f"{self.prefix}/forecast"

    @property
    def estimate(self) -> str:
        return f"{self.prefix}/estimate"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/truth"

    @property
    def config(self) -> str:
        return f"{self.prefix}/config"

    def diagnostics(self, role: str) -> str:
        return f"{self.prefix}/diagnostics/{check_id(role, 'role')}"

    def alive(self, role: str) -> str:
        return f"{self.prefix}/alive/{check_id(role, 'role')}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"


def site_keys(site: str) -> Keys:
    """Keys of the site-wide pseudo building ``_site`` (for processes that serve every building)."""
    return Keys(site, SITE_BUILDING)


@dataclass(frozen=True)
class KeyInfo:
    """A parsed key: ``kind`` is one of :data:`KINDS` or :data:`ROLE_KINDS`; ``role`` is set for the latter."""

    site: str
    building: str
    kind: str
    role: str | None = None

    @property
    def label(self) -> str:
        """``measurement`` or ``diagnostics/controller``: the name counters use."""
        return f"{self.kind}/{self.role}" if self.role else self.kind


def parse_key(key: str) -> KeyInfo | None:
    """Parse a cotwin key; None if it is not one -- including a key expression with wildcards
    (``cotwin/kolkata/*/command``: a put on it reaches every building's subscriber) or an invalid id."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        return None
    site, building, kind = parts[1], parts[2], parts[3]
    if not is_id(site) or not (building == SITE_BUILDING or is_id(building)):
        return None
    if kind in KINDS and len(parts) == 4:
        return KeyInfo(site, building, kind)
    if kind in ROLE_KINDS and len(parts) == 5 and is_id(parts[4]):
        return KeyInfo(site, building, kind, parts[4])
    return None
