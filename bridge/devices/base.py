"""The contract between cotwin's building-interface layer and a field protocol (BACnet/IP, Modbus TCP).

A point map (``bridge.pointmap``) says which cotwin signal sits on which device point and converts units
and checks ranges; below it, a protocol speaks only *device values*: the number a BMS tool would read
from the point (a BACnet present-value in the point's engineering units, a Modbus register decoded
with its data type and word order, before the map's scale and offset). Two roles per protocol:

- a :class:`Transport` (client) reads and writes a site's points, for the plant adapter that takes the
  twin's place on the Zenoh keys (``cotwin plant --bacnet MAP`` / ``--modbus MAP``);
- a :class:`DeviceServer` exposes points, for the twin as a device (``cotwin twin --serve-bacnet MAP``):
  the twin sets its measurements' values and reads back what a client commanded.

Both are asyncio (bacpypes3 is; pymodbus has an asyncio client and server). A failure on one point is a
:class:`PointError` naming the point, never an exception that takes a whole read down.
"""

from __future__ import annotations

import abc
import asyncio
from dataclasses import dataclass
from typing import Literal

__all__ = ["DevicePoint", "PointError", "Transport", "DeviceServer"]

ModbusTable = Literal["holding", "input", "coil", "discrete"]
ModbusType = Literal["int16", "uint16", "int32", "uint32", "float32"]


@dataclass(frozen=True)
class DevicePoint:
    """Where one point lives on a device, as a protocol needs it (units and ranges are the map's)."""

    name: str
    """The point's name in the map (every error names it)."""
    writable: bool = False
    """A command point (the adapter writes it) rather than a measurement."""
    # BACnet/IP
    address: str | None = None
    """The device's address, ``host:port`` (BACnet/IP, e.g. ``127.0.0.2:47808``; Modbus TCP ``127.0.0.1:5020``)."""
    device_instance: int | None = None
    """BACnet device object instance (0..4194302)."""
    object_type: str | None = None
    """BACnet object type as bacpypes3 spells it: ``analog-input``, ``analog-output``, ``analog-value``,
    ``binary-input``, ``binary-output``, ``binary-value``."""
    object_instance: int | None = None
    """BACnet object instance."""
    property: str = "present-value"
    """BACnet property read or written."""
    priority: int | None = None
    """BACnet priority-array slot the adapter writes at (1..16; None: the object has no priority array)."""
    cov: bool = False
    """Subscribe to change-of-value notifications instead of polling (BACnet)."""
    # Modbus TCP
    unit: int | None = None
    """Modbus unit (slave) id."""
    register: int | None = None
    """First register (or coil) address, 0-based."""
    table: ModbusTable = "holding"
    """Modbus table."""
    dtype: ModbusType = "float32"
    """How the register(s) decode to a number (32-bit types take two registers)."""
    word_order: Literal["big", "little"] = "big"
    """Order of the two 16-bit words of a 32-bit value (``big``: high word first)."""
    byte_order: Literal["big", "little"] = "big"
    """Order of the bytes within each 16-bit register."""


class PointError(Exception):
    """One point could not be read or written: ``point`` names it, ``reason`` is one of ``timeout``,
    ``refused`` (the device answered with an error or exception code), ``unknown`` (no such object or
    register), ``decode`` (the value could not be decoded), ``disconnected``."""

    def __init__(self, point: str, reason: str, detail: str = ""):
        super().__init__(f"point {point!r}: {reason}{': ' + detail if detail else ''}")
        self.point, self.reason, self.detail = point, reason, detail


class Transport(abc.ABC):
    """A client of one protocol; a site's points may sit on several devices of it."""

    @abc.abstractmethod
    async def open(self) -> None:
        """Bind/connect; raises OSError naming the address when that is impossible."""

    @abc.abstractmethod
    async def read(self, points: list[DevicePoint], timeout_s: float) -> dict[str, float | PointError]:
        """Read each point's device value; a point that failed maps to its :class:`PointError`."""

    @abc.abstractmethod
    async def write(self, point: DevicePoint, value: float, timeout_s: float) -> None:
        """Write a command point's device value (BACnet: at ``point.priority``); raises :class:`PointError`."""

    @abc.abstractmethod
    async def relinquish(self, point: DevicePoint, timeout_s: float) -> None:
        """Give the point back to the device (BACnet: write null at ``point.priority``; Modbus: no-op
        unless the map names a relinquish value); raises :class:`PointError`."""

    async def write_many(
        self, commands: list[tuple[DevicePoint, float | None]], timeout_s: float
    ) -> dict[str, PointError | None]:
        """Write several command points at once (value None: relinquish that point); each point maps to None
        (done) or its :class:`PointError`, none is skipped because another failed. This default runs
        :meth:`write`/:meth:`relinquish` concurrently; a protocol may batch (BACnet: one
        WritePropertyMultiple per device)."""

        async def one(point: DevicePoint, value: float | None) -> PointError | None:
            try:
                if value is None:
                    await self.relinquish(point, timeout_s)
                else:
                    await self.write(point, value, timeout_s)
            except PointError as exc:
                return exc
            return None

        done = await asyncio.gather(*(one(p, v) for p, v in commands))
        return {p.name: r for (p, _), r in zip(commands, done, strict=True)}

    @abc.abstractmethod
    async def close(self) -> None:
        """Release sockets (relinquishing is the caller's job, before this)."""


class DeviceServer(abc.ABC):
    """One protocol's device(s) serving points on loopback or a site network."""

    @abc.abstractmethod
    async def start(self) -> None:
        """Bind and serve; raises OSError naming the address when that is impossible."""

    @abc.abstractmethod
    def set_value(self, name: str, value: float) -> None:
        """Set a point's present device value (a measurement the twin publishes; KeyError for an unknown name)."""

    @abc.abstractmethod
    def commanded(self, name: str) -> float | None:
        """The effective value a client commanded on a writable point (BACnet: the highest-priority
        non-null slot of its priority array; None when every slot is relinquished)."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Stop serving and release sockets."""
