"""Modbus TCP for the point map: a pymodbus asyncio client (:class:`ModbusTransport`) and server
(:class:`ModbusServer`, the twin as a device).

A point is one coil or discrete input, or one or two 16-bit registers of a holding or input table decoded
as int16, uint16, int32, uint32 or float32. A 32-bit value's two words come high word first
(``word_order = "big"``) or low word first (``little``); ``byte_order = "little"`` swaps the two bytes of
each register (a device that sends them low byte first). :func:`encode_registers` and
:func:`decode_registers` are the one definition of that layout; the client and the server both call them.

The client groups the registers of one unit and table into as few requests as it can (gaps of a few
registers are read through), and reads point by point when a grouped request is refused, so that a refusal
names its point. Every failure is a :class:`~bridge.devices.base.PointError`: an exception response
(``unknown`` for an illegal address, ``refused`` otherwise), no answer within the timeout (``timeout``),
no connection (``disconnected``). After a timeout or a lost link the connection is dropped and opened again
on the next request, so a device that restarts is read again as soon as it listens.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections import defaultdict

from .base import DevicePoint, DeviceServer, PointError, Transport

__all__ = ["ModbusTransport", "ModbusServer", "encode_registers", "decode_registers", "register_count"]

log = logging.getLogger("cotwin.modbus")
# pymodbus logs each failed request with a dump of its recent frames; the failure comes back as a PointError
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

_FMT = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I", "float32": ">f"}
_INT_RANGE = {"int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-2**31, 2**31 - 1),
              "uint32": (0, 2**32 - 1)}
#: largest span of registers one request reads, and the largest gap read through to join two points
_MAX_SPAN, _MAX_GAP = 120, 8


def register_count(point: DevicePoint) -> int:
    """Registers a point takes (coils and discrete inputs: one bit)."""
    if point.table in ("coil", "discrete"):
        return 1
    return 2 if point.dtype in ("int32", "uint32", "float32") else 1


def _swap(words: list[int]) -> list[int]:
    return [((w & 0xFF) << 8) | (w >> 8) for w in words]


def encode_registers(point: DevicePoint, value: float) -> list[int]:
    """A device value as the point's registers (integer types round to the nearest; ValueError when the
    value does not fit the type)."""
    if point.dtype in _INT_RANGE:
        if not math.isfinite(value):
            raise ValueError(f"{value!r} is not a number for a {point.dtype} register")
        v = int(round(value))
        lo, hi = _INT_RANGE[point.dtype]
        if not lo <= v <= hi:
            raise ValueError(f"{value!r} does not fit a {point.dtype} register [{lo}, {hi}]")
        raw = struct.pack(_FMT[point.dtype], v)
    else:
        if math.isfinite(value) and abs(value) > 3.4028234e38:
            raise ValueError(f"{value!r} does not fit a float32 register")
        raw = struct.pack(">f", value)
    words = [int.from_bytes(raw[i:i + 2], "big") for i in range(0, len(raw), 2)]
    if point.word_order == "little":
        words.reverse()
    if point.byte_order == "little":
        words = _swap(words)
    return words


def decode_registers(point: DevicePoint, words: list[int]) -> float:
    """The point's registers as its device value (the inverse of :func:`encode_registers`)."""
    words = list(words)
    if point.byte_order == "little":
        words = _swap(words)
    if point.word_order == "little":
        words.reverse()
    raw = b"".join(int(w).to_bytes(2, "big") for w in words)
    return float(struct.unpack(_FMT[point.dtype], raw)[0])


def _split(address: str) -> tuple[str, int]:
    host, port = address.rsplit(":", 1)
    return host, int(port)


class ModbusTransport(Transport):
    """A Modbus TCP client of the devices the points name (one connection per address)."""

    def __init__(self, addresses: list[str] | None = None):
        self.addresses = list(dict.fromkeys(addresses or []))
        self._clients: dict[str, object] = {}
        self._locks: dict[str, asyncio.Lock] = defaultdict(asyncio.Lock)
        self.requests = 0
        """Requests sent (reads and writes)."""
        self.reconnects = 0

    async def open(self) -> None:
        for a in self.addresses:
            _split(a)  # a bad address is an error now
            try:
                await self._client(a, 1.0)
            except PointError as e:
                log.warning("modbus: %s not reachable yet (%s); reads will try again", a, e.reason)

    async def _client(self, address: str, timeout_s: float):
        from pymodbus.client import AsyncModbusTcpClient

        c = self._clients.get(address)
        if c is not None and c.connected:
            return c
        if c is not None:
            c.close()
            self.reconnects += 1
        host, port = _split(address)
        c = AsyncModbusTcpClient(host, port=port, timeout=timeout_s, retries=0, reconnect_delay=0)
        self._clients[address] = c
        try:
            ok = await asyncio.wait_for(c.connect(), timeout_s)
        except (TimeoutError, OSError):
            ok = False
        if not ok:
            c.close()
            self._clients.pop(address, None)
            raise PointError(address, "disconnected", f"no Modbus TCP connection to {address}")
        return c

    def _drop(self, address: str) -> None:
        c = self._clients.pop(address, None)
        if c is not None:
            c.close()

    async def _request(self, address: str, name: str, timeout_s: float, call):
        """One request on ``address``'s connection; failures as PointError naming ``name``."""
        from pymodbus.exceptions import ConnectionException, ModbusIOException

        async with self._locks[address]:
            try:
                c = await self._client(address, timeout_s)
            except PointError as e:
                raise PointError(name, "disconnected", e.detail) from None
            self.requests += 1
            try:
                rr = await asyncio.wait_for(call(c), timeout_s)
            except TimeoutError:
                self._drop(address)  # a late answer must not be taken for the next request's
                raise PointError(name, "timeout", f"no answer from {address} within {timeout_s:g} s") from None
            except ModbusIOException as e:
                self._drop(address)
                raise PointError(name, "timeout", f"{address}: {e}") from None
            except (ConnectionException, OSError) as e:
                self._drop(address)
                raise PointError(name, "disconnected", f"{address}: {e}") from None
        if rr.isError():
            code = getattr(rr, "exception_code", None)
            reason = "unknown" if code == 2 else "refused"
            raise PointError(name, reason, f"{address} answered exception code {code}")
        return rr

    @staticmethod
    def _groups(points: list[DevicePoint]) -> list[list[DevicePoint]]:
        """Points of one address, unit and table in runs of nearby registers."""
        by = defaultdict(list)
        for p in points:
            by[(p.address, p.unit, p.table)].append(p)
        out = []
        for ps in by.values():
            ps.sort(key=lambda p: p.register)
            run = [ps[0]]
            for p in ps[1:]:
                end = max(q.register + register_count(q) for q in run)
                if p.register - end <= _MAX_GAP and p.register + register_count(p) - run[0].register <= _MAX_SPAN:
                    run.append(p)
                else:
                    out.append(run)
                    run = [p]
            out.append(run)
        return out

    async def _read_run(self, run: list[DevicePoint], timeout_s: float) -> dict[str, float]:
        first = run[0]
        start = first.register
        count = max(p.register + register_count(p) for p in run) - start
        label = first.name if len(run) == 1 else f"{first.name} (+{len(run) - 1})"

        def call(c):
            kw = dict(count=count, device_id=first.unit if first.unit is not None else 1)
            return {"holding": c.read_holding_registers, "input": c.read_input_registers, "coil": c.read_coils,
                    "discrete": c.read_discrete_inputs}[first.table](start, **kw)

        rr = await self._request(first.address, label, timeout_s, call)
        out = {}
        for p in run:
            i = p.register - start
            if p.table in ("coil", "discrete"):
                out[p.name] = float(bool(rr.bits[i]))
            else:
                out[p.name] = decode_registers(p, rr.registers[i:i + register_count(p)])
        return out

    async def read(self, points: list[DevicePoint], timeout_s: float) -> dict[str, float | PointError]:
        out: dict[str, float | PointError] = {}
        for p in points:
            if p.register is None:
                out[p.name] = PointError(p.name, "unknown", "not a Modbus point (no register)")
        runs = self._groups([p for p in points if p.register is not None])

        async def one(run):
            try:
                out.update(await self._read_run(run, timeout_s))
            except PointError as e:
                if len(run) > 1 and e.reason in ("refused", "unknown"):  # find the point(s) at fault
                    for p in run:
                        try:
                            out.update(await self._read_run([p], timeout_s))
                        except PointError as e1:
                            out[p.name] = e1
                else:
                    for p in run:
                        out[p.name] = PointError(p.name, e.reason, e.detail)

        await asyncio.gather(*(one(r) for r in runs))
        return out

    async def write(self, point: DevicePoint, value: float, timeout_s: float) -> None:
        if point.table not in ("holding", "coil"):
            raise PointError(point.name, "refused", f"the {point.table} table is read-only")
        unit = point.unit if point.unit is not None else 1
        if point.table == "coil":
            def call(c):
                return c.write_coil(point.register, bool(value), device_id=unit)
        else:
            try:
                words = encode_registers(point, value)
            except ValueError as e:
                raise PointError(point.name, "decode", str(e)) from None

            def call(c):
                return c.write_registers(point.register, words, device_id=unit)
        await self._request(point.address, point.name, timeout_s, call)

    async def relinquish(self, point: DevicePoint, timeout_s: float) -> None:
        """Modbus has no priority array: nothing to do here (the adapter writes the map's
        ``relinquish_value`` where one is given)."""

    async def close(self) -> None:
        for a in list(self._clients):
            self._drop(a)


class ModbusServer(DeviceServer):
    """The points as Modbus TCP devices: one TCP server per address, one device per unit id, four tables each.

    Fault injection (tests, and a site engineer's dry run): ``refuse_writes`` holds names of points whose
    writes are answered with exception code 4 (device failure); ``silent`` holds addresses whose requests go
    unanswered (a device that hangs).
    """

    def __init__(self, points: list[DevicePoint]):
        self.points = {p.name: p for p in points}
        if len(self.points) != len(points):
            raise ValueError("modbus server: each point name once")
        self.refuse_writes: set[str] = set()
        self.silent: set[str] = set()
        self._servers: dict[str, object] = {}
        self._written: set[str] = set()
        self.writes = 0
        # registers per (address, unit, table): sized to the highest register used
        size: dict[tuple, int] = defaultdict(int)
        for p in points:
            if p.register is None or p.address is None:
                raise ValueError(f"modbus server: point {p.name!r} has no address or register")
            k = (p.address, p.unit if p.unit is not None else 1, p.table)
            size[k] = max(size[k], p.register + register_count(p))
        self._size = dict(size)
        self._store: dict[tuple, list[int]] = {}

    def _regs(self, p: DevicePoint) -> list[int]:
        return self._store[(p.address, p.unit if p.unit is not None else 1, p.table)]

    def _by_register(self, address: str, unit: int, fc: int, start: int, count: int) -> list[str]:
        table = {5: "coil", 15: "coil", 6: "holding", 16: "holding"}.get(fc)
        return [p.name for p in self.points.values() if p.address == address and (p.unit or 1) == unit
                and p.table == table and p.register < start + count and start < p.register + register_count(p)]

    @property
    def addresses(self) -> list[str]:
        return sorted({k[0] for k in self._size})

    async def start(self, address: str | None = None) -> None:
        """Serve every address (or only ``address``: a device that restarts, with its registers cleared)."""
        from pymodbus.constants import ExcCodes
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        addresses = [address] if address is not None else self.addresses
        for address in addresses:
            devices = []
            for unit in sorted({k[1] for k in self._size if k[0] == address}):
                blocks = []
                for table in ("coil", "discrete", "holding", "input"):
                    n = max(self._size.get((address, unit, table), 0), 1)
                    if table in ("coil", "discrete"):
                        blocks.append([SimData(0, count=16 * ((n + 15) // 16), values=False, datatype=DataType.BITS)])
                    else:
                        blocks.append([SimData(0, count=n, values=0, datatype=DataType.REGISTERS)])

                async def action(fc, start_address, address_, count, registers, values, _a=address, _u=unit):
                    while _a in self.silent:  # a hung device: no answer while it is silent
                        await asyncio.sleep(0.05)
                    if values is not None and fc in (5, 6, 15, 16):
                        names = self._by_register(_a, _u, fc, address_, count)
                        if any(n in self.refuse_writes for n in names):
                            return ExcCodes.DEVICE_FAILURE
                        self._written.update(names)
                        self.writes += 1
                    return None

                devices.append(SimDevice(unit, simdata=tuple(blocks), action=action))
            host, port = _split(address)
            srv = ModbusTcpServer(devices, address=(host, port))
            try:
                await srv.serve_forever(background=True)
            except (RuntimeError, OSError) as e:
                await self.stop()
                raise OSError(f"modbus server: cannot listen on {address}: {e}") from None
            for unit in sorted({k[1] for k in self._size if k[0] == address}):
                blocks = srv.context.devices[unit].block  # the runtime's register lists (c, d, h, i)
                for table, key in (("coil", "c"), ("discrete", "d"), ("holding", "h"), ("input", "i")):
                    self._store[(address, unit, table)] = blocks[key][2]
            self._servers[address] = srv
            self._written -= {p.name for p in self.points.values() if p.address == address}
        log.info("modbus server: %d point(s) on %s", len(self.points), ", ".join(addresses))

    def set_value(self, name: str, value: float) -> None:
        p = self.points[name]
        regs = self._regs(p)
        if p.table in ("coil", "discrete"):
            word, bit = divmod(p.register, 16)
            regs[word] = (regs[word] | (1 << bit)) if value else (regs[word] & ~(1 << bit))
        else:
            regs[p.register:p.register + register_count(p)] = encode_registers(p, value)

    def value(self, name: str) -> float:
        """A point's present device value."""
        p = self.points[name]
        regs = self._regs(p)
        if p.table in ("coil", "discrete"):
            word, bit = divmod(p.register, 16)
            return float(bool(regs[word] >> bit & 1))
        return decode_registers(p, regs[p.register:p.register + register_count(p)])

    def commanded(self, name: str) -> float | None:
        """The value a client wrote (None before the first write since the server started)."""
        if name not in self.points:
            raise KeyError(name)
        return self.value(name) if name in self._written else None

    def forget(self, name: str) -> None:
        """Treat a command point as never written again (the twin's local control takes it back)."""
        self._written.discard(name)

    async def stop(self, address: str | None = None) -> None:
        """Stop serving (every address, or only ``address``)."""
        for a in [address] if address is not None else list(self._servers):
            srv = self._servers.pop(a, None)
            if srv is not None:
                await srv.shutdown()
