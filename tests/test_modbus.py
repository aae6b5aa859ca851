"""Modbus TCP: the register layout against hand-written words, and a real pymodbus client and server on
loopback (grouped reads, exception codes, timeouts, a device restart)."""

from __future__ import annotations

import asyncio
import time

import pytest

from bridge.devices.base import DevicePoint, PointError
from bridge.devices.modbus import ModbusServer, ModbusTransport, decode_registers, encode_registers
from bridge.session import free_port

pytestmark = pytest.mark.timeout(60)


def P(dtype="float32", **kw) -> DevicePoint:
    return DevicePoint(kw.pop("name", "p"), address="127.0.0.1:1", unit=1, register=0, dtype=dtype, **kw)


@pytest.mark.parametrize("point, value, words", [
    (P("float32"), 21.5, [0x41AC, 0x0000]),                                   # 0x41AC0000
    (P("float32", word_order="little"), 21.5, [0x0000, 0x41AC]),
    (P("float32", byte_order="little"), 21.5, [0xAC41, 0x0000]),
    (P("float32", word_order="little", byte_order="little"), -1.0, [0x0000, 0x80BF]),   # 0xBF800000
    (P("int32"), -70000, [0xFFFE, 0xEE90]),
    (P("int32", word_order="little"), 70000, [0x1170, 0x0001]),              # 0x00011170
    (P("uint32"), 4_000_000_000, [0xEE6B, 0x2800]),
    (P("int16"), -2, [0xFFFE]),
    (P("uint16", byte_order="little"), 0x1234, [0x3412]),
])
def test_register_layout_by_hand(point, value, words):
    assert encode_registers(point, value) == words
    assert decode_registers(point, words) == value


def test_integers_round_and_refuse_what_does_not_fit():
    assert encode_registers(P("int16"), 12.6) == [13]
    with pytest.raises(ValueError, match=r"40000 does not fit a int16"):
        encode_registers(P("int16"), 40000)
    with pytest.raises(ValueError, match=r"does not fit a uint16"):
        encode_registers(P("uint16"), -1)
    with pytest.raises(ValueError, match=r"not a number"):
        encode_registers(P("int32"), float("nan"))


def _points(address: str) -> list[DevicePoint]:
    return [DevicePoint("t", address=address, unit=1, register=0, table="input", dtype="float32", word_order="little"),
            DevicePoint("soc", address=address, unit=1, register=2, table="input", dtype="uint16"),
            DevicePoint("e", address=address, unit=1, register=5, table="input", dtype="int32", byte_order="little"),
            DevicePoint("grid", address=address, unit=1, register=3, table="discrete"),
            DevicePoint("cmd", True, address=address, unit=1, register=10, table="holding", dtype="int16"),
            DevicePoint("on", True, address=address, unit=2, register=4, table="coil")]


def test_client_and_server_on_loopback():
    async def main():
        a = f"127.0.0.1:{free_port()}"
        pts = _points(a)
        srv = ModbusServer(pts)
        await srv.start()
        srv.set_value("t", 21.5)
        srv.set_value("soc", 4321)
        srv.set_value("e", -70000)
        srv.set_value("grid", 1)
        cli = ModbusTransport([a])
        await cli.open()
        try:
            got = await cli.read(pts[:4], 1.0)
            assert got == {"t": 21.5, "soc": 4321.0, "e": -70000.0, "grid": 1.0}
            assert cli.requests == 2          # input registers 0..6 in one request, the discrete input in another
            assert srv.commanded("cmd") is None
            await cli.write(pts[4], -123.4, 1.0)
            await cli.write(pts[5], 1.0, 1.0)
            assert srv.commanded("cmd") == -123.0 and srv.commanded("on") == 1.0
            srv.refuse_writes.add("cmd")
            with pytest.raises(PointError, match=r"'cmd': refused: .* exception code 4") as e:
                await cli.write(pts[4], 5.0, 1.0)
            assert e.value.reason == "refused" and srv.commanded("cmd") == -123.0
            bad = DevicePoint("ghost", address=a, unit=1, register=40, table="input", dtype="float32")
            got = await cli.read([pts[0], bad], 1.0)
            assert got["t"] == 21.5 and got["ghost"].reason == "unknown"   # the grouped read is split to name it
            srv.silent.add(a)
            t0 = time.perf_counter()
            got = await cli.read(pts[:1], 0.2)
            assert got["t"].reason == "timeout" and time.perf_counter() - t0 < 1.0
            srv.silent.clear()
            await srv.stop()
            got = await cli.read(pts[:1], 0.2)
            assert got["t"].reason == "disconnected"
            await srv.start()                 # the device restarts: registers cleared, read again at once
            srv.set_value("t", 3.25)
            assert (await cli.read(pts[:1], 0.5)) == {"t": 3.25}
            assert srv.commanded("cmd") is None   # a restarted device holds no command
        finally:
            await cli.close()
            await srv.stop()

    asyncio.run(main())


def test_a_server_on_a_busy_port_says_which():
    async def main():
        a = f"127.0.0.1:{free_port()}"
        s1 = ModbusServer(_points(a))
        await s1.start()
        try:
            with pytest.raises(OSError, match=rf"cannot listen on {a}"):
                await ModbusServer(_points(a)).start()
        finally:
            await s1.stop()

    asyncio.run(main())


def test_point_io_converts_checks_ranges_clips_and_relinquishes():
    """The adapter's point layer on the default map's Modbus devices (inverter, genset): a reading outside
    its range is refused and counted, a command outside its range clipped and counted, relinquishing
    writes the map's relinquish values."""
    from hil_helpers import modbus_map

    from bridge.plant_adapter import PointIO, make_servers, make_transports

    pm = modbus_map()

    async def main():
        srv = make_servers(pm)["modbus"]
        await srv.start()
        io = PointIO(pm, make_transports(pm))
        await io.open()
        try:
            soc, dg = pm.points["soc"], pm.points["dg_power_kw"]
            srv.set_value("soc", 5432)                     # 54.32 % in 0.01 % steps
            srv.set_value("dg_power_kw", 1234)             # 12.34 kW in 10 W steps
            got = await io.read_raw([soc, dg])
            assert got == {"soc": pytest.approx(0.5432), "dg_power_kw": pytest.approx(12.34)}
            srv.set_value("dg_power_kw", 3100)             # 31 kW: beyond the map's range [0, 30]
            got = await io.read_raw([dg])
            assert got == {"dg_power_kw": None} and io.out_of_range == {"dg_power_kw": 1}
            assert await io.write("command.battery_kw", -7.25)
            assert srv.value("command.battery_kw") == -7250.0            # int32 in W
            assert await io.write("command.battery_kw", 40.0)            # beyond [-15, 15] kW: clipped
            assert srv.value("command.battery_kw") == 15000.0 and io.clipped == {"command.battery_kw": 1}
            assert await io.write("command.flow_kg_s.z2", 0.3)           # L/s at 1.2 kg/m3
            assert srv.value("command.flow_kg_s.z2") == pytest.approx(250.0)
            await io.write("command.dg_kw", 20.0)
            assert await io.relinquish_all() == 0
            assert srv.value("command.battery_kw") == 0.0 and srv.value("command.dg_kw") == 0.0
            assert srv.value("command.flow_kg_s.z2") == pytest.approx(250.0)   # no relinquish value: untouched
        finally:
            await io.close()
            await srv.stop()

    asyncio.run(main())
