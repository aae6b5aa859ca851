"""Helpers of the hardware-interface tests: an all-Modbus variant of the default building's point map on
free loopback ports, and a twin as a device run in a thread of its own (its own event loop)."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

from bridge.pointmap import PointMap, map_document, modbus_variant, parse_pointmap
from bridge.session import free_port

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP = ROOT / "examples" / "pointmap-default.toml"


def default_map_doc() -> dict:
    return map_document(DEFAULT_MAP)


def modbus_doc(doc: dict | None = None) -> dict:
    """The default map on Modbus alone (:func:`bridge.pointmap.modbus_variant`), every device on a free
    loopback port, the handshake on a device of its own."""
    return modbus_variant(doc or default_map_doc(), free_port)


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
        """Start it, and wait until its devices listen."""
        self.thread.start()
        while not self.dev.serving.wait(0.05):
            if not self.thread.is_alive():
                raise AssertionError(f"the twin device did not start: {self.error!r}")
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


def bacnet_doc(ip: str) -> dict:
    """The default map as shipped (the BMS on BACnet/IP, here at ``ip``:47808, a loopback address of the test's
    own), the inverter and the genset on Modbus at free loopback ports."""
    doc = default_map_doc()
    doc["devices"]["bms"]["address"] = f"{ip}:47808"
    for k in ("inverter", "genset"):
        doc["devices"][k]["address"] = f"127.0.0.1:{free_port()}"
    return doc
