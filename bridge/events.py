"""The monitor's event log: what an engineer should be told about, derived from one building's messages.

:class:`BuildingEvents` reads the messages the recorder receives and returns
:class:`Event` (a line of the event log, with a level) and :class:`State` (a change on a state lane):

============== ======= =================================================================================
topic          level   when
============== ======= =================================================================================
``run``        INFO    the first measurement of the building; the closing one
``fallback``   WARN    a slot ran on the twin's local fallback (no valid command in time); INFO when the
                       controller's commands are back
``comfort``    WARN    zones whose reading leaves the comfort band by more than
                       :data:`COMFORT_MARGIN_K`; INFO when they are back inside the band
``solver``     ERROR   the controller raised (its safe setpoints went out) or its solver failed and it
                       fell back; INFO when it solves again
``rejected``   WARN    a process (or the recorder) rejected messages that did not validate (counts and
                       the last reason; the recorder's own thinned out after the first few)
``dropped``    WARN    a process dropped messages because its inbox was full
``sensor``     WARN    the estimator finds a zone's sensor stuck, or refuses the SOC reading
``liveliness`` INFO    a process's liveliness token appears; WARN when it disappears during the run
============== ======= =================================================================================

State lanes (``status/...``): ``mode`` (controller / fallback), ``zones`` (all in band / k out of band),
``zone/<zone>`` (in band / too warm / too cold), ``solver`` (ok / failed), ``alive/<role>`` (alive / gone).

The margin keeps noisy readings at the edge of the band from flapping: a zone enters "too warm" when its
reading is more than the margin above the band, and leaves it when the reading is back inside the band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Event", "State", "BuildingEvents", "COMFORT_MARGIN_K", "LANES", "thinned"]

#: a reading this far outside the comfort band starts a comfort event (noise at the edge does not) [K]
COMFORT_MARGIN_K = 0.5

IN_BAND, TOO_WARM, TOO_COLD, NO_READING = "in band", "too warm", "too cold", "no reading yet"
#: the values of each state lane, with their colours (green: as it should be)
LANES = {
    "mode": (("controller", (46, 160, 67)), ("fallback", (214, 69, 65))),
    "zone": ((IN_BAND, (46, 160, 67)), (TOO_WARM, (214, 69, 65)), (TOO_COLD, (52, 120, 200)),
             (NO_READING, (140, 140, 140))),
    "solver": (("ok", (46, 160, 67)), ("failed", (214, 69, 65))),
    "alive": (("alive", (46, 160, 67)), ("gone", (214, 69, 65))),
}


@dataclass(frozen=True)
class Event:
    topic: str
    level: str
    """Rerun's text-log level: INFO, WARN or ERROR."""
    text: str
    previous_slot: bool = False
    """Stamp it at the start of the previous slot (what a measurement reports about the slot before)."""


@dataclass(frozen=True)
class State:
    lane: str
    """``mode``, ``zones``, ``zone/<zone>``, ``solver`` or ``alive/<role>``."""
    value: str
    previous_slot: bool = False


def thinned(n: int) -> bool:
    """Report the n-th occurrence? The first five, then every power of two."""
    return n <= 5 or n & (n - 1) == 0


def _fmt(x: float) -> str:
    return f"{x:.1f}"


class BuildingEvents:
    """Events and state changes of one building, from its messages in arrival order."""

    def __init__(self, building: str, zones: list[str]):
        self.building = building
        self.zones = list(zones)
        self.started = False
        self.finished = False
        self.fallback: bool | None = None
        self.zone_state: list[str] = []
        self.solver_ok: bool | None = None
        self.counts: dict[tuple[str, str], int] = {}  # (role, label) -> rejected so far
        self.dropped: dict[str, int] = {}
        self.recorder_rejected: dict[str, int] = {}
        self.stuck: set[int] = set()
        self.soc_refused = False
        self.alive: dict[str, bool] = {}

    def _zone(self, i: int) -> str:
        return self.zones[i] if i < len(self.zones) else f"z{i + 1}"

    # -- measurement: run start and end, fallback, comfort
    def measurement(self, m) -> list[Event | State]:
        out: list[Event | State] = []
        if not self.started:
            self.started = True
            out.append(Event("run", "INFO", f"{self.building}: first measurement, {m.sim_time} (slot {m.slot})"))
        fb = bool(m.fallback)
        if m.slot > 0 and fb != self.fallback:
            if fb:
                out.append(Event("fallback", "WARN", f"{self.building}: fallback on from "
                                 f"{_clock(m.sim_time, -m.slot_s)}: no valid command in time, the twin's thermostat "
                                 "runs", previous_slot=True))
            elif self.fallback:
                out.append(Event("fallback", "INFO", f"{self.building}: fallback off: the controller's commands are "
                                 "back", previous_slot=True))
            out.append(State("mode", "fallback" if fb else "controller", previous_slot=True))
        elif self.fallback is None:
            out.append(State("mode", "fallback" if fb else "controller"))
        self.fallback = fb
        out.extend(self._comfort(m))
        if m.final and not self.finished:
            self.finished = True
            out.append(Event("run", "INFO", f"{self.building}: closing measurement, {m.sim_time}: the run is over "
                             f"({m.slot} slots)"))
        return out

    def _comfort(self, m) -> list[Event | State]:
        lo, hi = m.comfort_lower_c, m.comfort_upper_c
        readings = list(m.zone_temperature_c)
        if self.zone_state and len(self.zone_state) != len(readings):
            self.zone_state = []  # another number of zones (before the building's config was known)
        first = not self.zone_state
        if first:
            self.zone_state = [NO_READING] * len(readings)
        out: list[Event | State] = []
        warm, cold, back = [], [], []
        for i, t in enumerate(readings):
            if t is None or not math.isfinite(t):
                if first:
                    out.append(State(f"zone/{self._zone(i)}", NO_READING))
                continue  # a missing reading changes nothing
            old = self.zone_state[i]
            if t > hi + COMFORT_MARGIN_K:
                new = TOO_WARM
            elif t < lo - COMFORT_MARGIN_K:
                new = TOO_COLD
            elif lo <= t <= hi or old == NO_READING:
                new = IN_BAND
            else:
                new = old  # within the margin: no change either way
            if new != old or first:
                self.zone_state[i] = new
                out.append(State(f"zone/{self._zone(i)}", new))
                if new == TOO_WARM:
                    warm.append(f"{self._zone(i)} {_fmt(t)}")
                elif new == TOO_COLD:
                    cold.append(f"{self._zone(i)} {_fmt(t)}")
                elif not first and old != NO_READING:
                    back.append(self._zone(i))
        band = f"band {_fmt(lo)}-{_fmt(hi)} C"
        if warm:
            out.append(Event("comfort", "WARN", f"{self.building}: too warm: {', '.join(warm)} C ({band})"))
        if cold:
            out.append(Event("comfort", "WARN", f"{self.building}: too cold: {', '.join(cold)} C ({band})"))
        if back:
            out.append(Event("comfort", "INFO", f"{self.building}: back in band: {', '.join(back)} ({band})"))
        if warm or cold or back or first:
            n_out = sum(s in (TOO_WARM, TOO_COLD) for s in self.zone_state)
            out.append(State("zones", "all in band" if n_out == 0 else f"{n_out} out of band"))
        return out

    # -- diagnostics: solver failures, rejected and dropped messages, sensors
    def diagnostics(self, role: str, data: dict) -> list[Event | State]:
        out: list[Event | State] = []
        counters = data.get("counters") if isinstance(data.get("counters"), dict) else {}
        rejected = counters.get("rejected") if isinstance(counters.get("rejected"), dict) else {}
        last_error = counters.get("last_error") if isinstance(counters.get("last_error"), dict) else {}
        for label, n in rejected.items():
            if not isinstance(n, int):
                continue
            before = self.counts.get((role, label), 0)
            if n > before:
                self.counts[(role, label)] = n
                reason = str(last_error.get(label, ""))[:160]
                out.append(Event("rejected", "WARN", f"{self.building}: {role} rejected {n - before} message(s) on "
                                 f"{label} ({n} so far): {reason}"))
        dropped = data.get("dropped")
        if isinstance(dropped, int) and dropped > self.dropped.get(role, 0):
            new = dropped - self.dropped.get(role, 0)
            out.append(Event("dropped", "WARN", f"{self.building}: {role} dropped {new} message(s) ({dropped} so far): "
                             "its inbox was full"))
            self.dropped[role] = dropped
        if role == "controller":
            out.extend(self._solver(data))
        inner = data.get("estimator_diagnostics")
        if role == "estimator" and isinstance(inner, dict):
            out.extend(self._sensors(inner))
        return out

    def _solver(self, data: dict) -> list[Event | State]:
        inner = data.get("diagnostics") if isinstance(data.get("diagnostics"), dict) else {}
        status = data.get("status")
        if status is None and not inner:
            return []  # a closing or bookkeeping message, no slot decided
        failed, text = False, ""
        if status == "error":
            failed, text = True, f"{self.building}: the controller failed: its safe setpoints were sent"
        elif inner.get("fallback"):
            failed = True
            text = (f"{self.building}: {data.get('controller', 'controller')} solve failed "
                    f"({inner.get('status', '?')}): fell back to {inner['fallback']}")
        out: list[Event | State] = []
        if failed:
            out.append(Event("solver", "ERROR", text))
        elif self.solver_ok is False:
            out.append(Event("solver", "INFO", f"{self.building}: the controller solves again "
                             f"({inner.get('status', status)})"))
        if self.solver_ok is None or failed == self.solver_ok:
            out.append(State("solver", "failed" if failed else "ok"))
        self.solver_ok = not failed
        return out

    def _sensors(self, inner: dict) -> list[Event | State]:
        out: list[Event | State] = []
        stuck = inner.get("stuck_zones")
        if isinstance(stuck, list):
            now = {int(i) for i in stuck if isinstance(i, int)}
            new = sorted(now - self.stuck)
            if new:
                names = ", ".join(self._zone(i) for i in new)
                out.append(Event("sensor", "WARN", f"{self.building}: sensor of {names} stuck (the estimator "
                                 "predicts without it)"))
            freed = sorted(self.stuck - now)
            if freed:
                out.append(Event("sensor", "INFO", f"{self.building}: the sensor of "
                                 f"{', '.join(self._zone(i) for i in freed)} moves again"))
            self.stuck = now
        soc = bool(inner.get("soc_rejected", False))
        if soc and not self.soc_refused:
            out.append(Event("sensor", "WARN", f"{self.building}: the estimator refuses the SOC reading (outside its "
                             "gate)"))
        self.soc_refused = soc
        return out

    # -- what the recorder sees itself
    def rejected_by_recorder(self, label: str, reason: str) -> list[Event]:
        n = self.recorder_rejected.get(label, 0) + 1
        self.recorder_rejected[label] = n
        if not thinned(n):
            return []
        return [Event("rejected", "WARN", f"{self.building}: a payload on {label} did not validate ({n} so far): "
                      f"{reason[:160]}")]

    def dropped_by_recorder(self, n_new: int, total: int) -> list[Event]:
        return [Event("dropped", "WARN", f"{self.building}: the recorder dropped {n_new} message(s) ({total} so far): "
                      "its inbox was full")]

    def liveliness(self, role: str, alive: bool) -> list[Event | State]:
        if self.alive.get(role) == alive:
            return []
        self.alive[role] = alive
        if alive:
            ev = Event("liveliness", "INFO", f"{self.building}: {role} alive")
        elif self.finished:
            ev = Event("liveliness", "INFO", f"{self.building}: {role} gone (the run is over)")
        else:
            ev = Event("liveliness", "WARN", f"{self.building}: {role} gone")
        return [ev, State(f"alive/{role}", "alive" if alive else "gone")]


def _clock(iso: str, offset_s: float = 0.0) -> str:
    """``2024-05-20T10:00:00`` shifted by ``offset_s`` -> ``09:30``."""
    import datetime as dt

    try:
        t = dt.datetime.fromisoformat(iso) + dt.timedelta(seconds=offset_s)
    except ValueError:
        return iso
    return t.strftime("%H:%M")
