"""Helpers of the hardware-interface tests: an all-Modbus variant of the default building's point map on
free loopback ports, and a twin as a device run in a thread of its own (its own event loop)."""

from __future__ import annotations

import asyncio
import copy
import threading
import tomllib
from pathlib import Path

from bridge.pointmap import PointMap, parse_pointmap
from bridge.session import free_port

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP = ROOT / "examples" / "pointmap-default.toml"


def default_map_doc() -> dict:
    return tomllib.loads(DEFAULT_MAP.read_text())


def _walk(tree: dict, prefix: str = ""):
    for k, v in tree.items():
        name = f"{prefix}.{k}" if prefix else k
        if "device" in v:
            yield name, v
        else:
            yield from _walk(v, name)


def modbus_doc(doc: dict | None = None) -> dict:
    """The default map with the BMS moved to Modbus (every point keeps its units; the BACnet objects become
    float32 registers, binary ones discrete inputs), the handshake on a device of its own (a fault on the
    inverter or the genset then leaves the lockstep pace alone) and every device on a free loopback port."""
    doc = copy.deepcopy(doc or default_map_doc())
    doc["devices"]["sync"] = {"protocol": "modbus", "address": "127.0.0.1:1", "unit": 9}
    for t in doc["points"]["sync"].values():
        t["device"] = "sync"
    bms = doc["devices"]["bms"]
    doc["devices"]["bms"] = {"protocol": "modbus", "address": bms["address"], "unit": 3}
    for d in doc["devices"].values():
        d["address"] = f"127.0.0.1:{free_port()}"
    reg = {"input": 0, "holding": 0, "discrete": 0}
    for _, t in _walk(doc["points"]):
        if t["device"] != "bms":
            continue
        otype = t.pop("object").split(":")[0]
        t.pop("cov", None)
        t.pop("priority", None)
        if otype.startswith("binary"):
            t["table"] = "discrete"
            t["register"] = reg["discrete"]
            reg["discrete"] += 1
        else:
            table = "holding" if otype == "analog-output" else "input"
            t.update(table=table, register=reg[table], type="float32")
            reg[table] += 2
    return doc


def modbus_map(doc: dict | None = None) -> PointMap:
    return parse_pointmap(modbus_doc(doc), "modbus-variant")


class DeviceThread:
    """A :class:`bridge.twin_device.DeviceTwin` run in a thread (its own event loop) until it ends."""

    def __init__(self, dev):
        self.dev = dev
        self.stop = threading.Event()
        self.summary = None
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            self.summary = asyncio.run(self.dev.run(self.stop))
        except BaseException as e:  # noqa: BLE001 - reported by join()
            self.error = e

    def start(self) -> DeviceThread:
        self.thread.start()
        return self

    def join(self, timeout: float = 120.0) -> dict:
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(10)
            raise AssertionError("the twin device did not finish")
        if self.error is not None:
            raise self.error
        return self.summary
