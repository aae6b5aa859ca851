"""BACnet/IP on loopback: a real bacpypes3 server (the twin as a device) and client (the plant adapter).

Every test binds its own loopback address and port (127.0.0.3x:4793x) so that xdist workers never share
one; the client takes an ephemeral port on 127.0.0.1. Each test runs its own event loop and checks that
nothing is left running when it ends.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from bridge.devices.bacnet import BACnetServer, BACnetTransport
from bridge.devices.base import DevicePoint, PointError, Transport


def run(coro, limit_s: float = 20.0):
    """Run one test body in a fresh loop; fail if it leaves tasks behind."""

    async def body():
        await asyncio.wait_for(coro, limit_s)
        await asyncio.sleep(0.01)
        left = [t for t in asyncio.all_tasks() if t is not asyncio.current_task() and not t.done()]
        assert not left, f"tasks left running: {left}"

    asyncio.run(body())


def points(address: str, device: int = 100) -> list[DevicePoint]:
    """A zone's worth of points on one device: measurements, then commands at priority 8."""
    common = dict(address=address, device_instance=device)
    return [
        DevicePoint("zone1_temperature", object_type="analog-input", object_instance=1, **common),
        DevicePoint("outdoor_temperature", object_type="analog-input", object_instance=2, **common),
        DevicePoint("battery_soc", object_type="analog-value", object_instance=3, **common),
        DevicePoint("generator_running", object_type="binary-input", object_instance=4, **common),
        DevicePoint(
            "zone1_airflow", writable=True, priority=8, object_type="analog-output", object_instance=5, **common
        ),
        DevicePoint(
            "generator_enable", writable=True, priority=8, object_type="binary-output", object_instance=6, **common
        ),
        DevicePoint(
            "battery_power", writable=True, priority=8, object_type="analog-value", object_instance=7, **common
        ),
    ]


UNITS = {
    "zone1_temperature": "degrees-celsius",
    "outdoor_temperature": "degrees-fahrenheit",
    "battery_soc": "percent",
    "zone1_airflow": "kilograms-per-second",
    "battery_power": "kilowatts",
}
INITIAL = {
    "zone1_temperature": 21.3,
    "outdoor_temperature": 95.5,
    "battery_soc": 62.5,
    "generator_running": 1.0,
    "zone1_airflow": 0.25,
    "battery_power": -3.0,
}


def by_name(pts: list[DevicePoint]) -> dict[str, DevicePoint]:
    return {p.name: p for p in pts}


def test_read_values_and_units():
    pts = points("127.0.0.31:47931")

    async def body():
        server = BACnetServer(pts, units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                got = await tr.read(pts, 1.0)
                assert list(got) == [p.name for p in pts]
                expected = {**INITIAL, "generator_enable": 0.0}
                for name, v in expected.items():
                    # BACnet Real is a single: 21.3 comes back as 21.2999992
                    np.testing.assert_allclose(got[name], v, rtol=1e-7, err_msg=name)
                assert got["zone1_temperature"] != 21.3  # really through a 32-bit float
                units = await tr.read_units(pts, 1.0)
                assert {k: units[k] for k in UNITS} == UNITS
                assert units["generator_running"].reason == "unknown"  # binary objects carry no units
                # a measurement the twin updates; a command point's relinquish default
                server.set_value("zone1_temperature", 18.75)
                server.set_value("generator_running", 0.0)
                server.set_value("zone1_airflow", 0.5)
                got = await tr.read(pts, 1.0)
                assert got["zone1_temperature"] == 18.75
                assert got["generator_running"] == 0.0
                assert got["zone1_airflow"] == 0.5
                assert server.commanded("zone1_airflow") is None  # nobody commands it: not the default
                assert tr.counters["rpm"] >= 3 and tr.counters["rp"] == 0
                assert tr.last_update_s("zone1_temperature") < 1.0
                assert tr.last_update_s("never_read") is None
        finally:
            await server.stop()

    run(body())


def test_read_property_fallback_when_the_device_refuses_rpm():
    pts = points("127.0.0.32:47932")

    async def body():
        server = BACnetServer(pts, units=UNITS, initial=INITIAL, rpm=False)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                for _ in range(2):
                    got = await tr.read(pts, 1.0)
                    np.testing.assert_allclose(got["battery_soc"], 62.5)
                    np.testing.assert_allclose(got["outdoor_temperature"], 95.5)
                assert tr.counters["rpm_fallbacks"] == 1  # tried once, then ReadProperty only
                assert tr.counters["rpm"] == 1
                assert tr.counters["rp"] == 2 * len(pts)
        finally:
            await server.stop()

    run(body())


def test_priority_array_write_and_relinquish():
    pts = by_name(points("127.0.0.33:47933"))
    flow_hi = pts["zone1_airflow"]  # priority 8
    flow_lo = replace(flow_hi, name="zone1_airflow_p12", priority=12)

    async def body():
        server = BACnetServer(list(pts.values()), units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                await tr.write(flow_lo, 0.125, 1.0)
                assert server.commanded("zone1_airflow") == 0.125
                await tr.write(flow_hi, 0.75, 1.0)
                await tr.write(flow_lo, 0.375, 1.0)  # a lower priority cannot override priority 8
                slots = server.priority_array("zone1_airflow")
                assert slots[7] == 0.75 and slots[11] == 0.375
                assert [i for i, v in enumerate(slots) if v is not None] == [7, 11]
                assert server.commanded("zone1_airflow") == 0.75
                assert (await tr.read([flow_hi], 1.0))["zone1_airflow"] == 0.75
                await tr.relinquish(flow_hi, 1.0)  # the lower priority shows through
                assert server.commanded("zone1_airflow") == 0.375
                assert (await tr.read([flow_hi], 1.0))["zone1_airflow"] == 0.375
                await tr.relinquish(flow_lo, 1.0)  # all relinquished: None, present-value = default
                assert server.commanded("zone1_airflow") is None
                assert (await tr.read([flow_hi], 1.0))["zone1_airflow"] == 0.25
                # binary output and commandable analog value
                await tr.write(pts["generator_enable"], 1.0, 1.0)
                await tr.write(pts["battery_power"], 4.5, 1.0)
                assert server.commanded("generator_enable") == 1.0
                assert server.commanded("battery_power") == 4.5
                await tr.relinquish(pts["generator_enable"], 1.0)
                assert server.commanded("generator_enable") is None
                got = await tr.read([pts["generator_enable"], pts["battery_power"]], 1.0)
                assert got == {"generator_enable": 0.0, "battery_power": 4.5}
                with pytest.raises(ValueError, match="zone1_temperature"):
                    server.commanded("zone1_temperature")
                with pytest.raises(ValueError, match="finite"):
                    await tr.write(flow_hi, float("nan"), 1.0)
        finally:
            await server.stop()

    run(body())


def test_write_many_one_request_per_device_each_point_its_outcome():
    a = by_name(points("127.0.0.49:47949", device=301))
    b = by_name([replace(p, name="b_" + p.name, address="127.0.0.50:47949", device_instance=302) for p in a.values()])
    dead = replace(a["zone1_airflow"], name="dead_airflow", address="127.0.0.51:47949")

    async def body():
        server = BACnetServer([*a.values(), *b.values()], initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                cmds = [
                    (a["zone1_airflow"], 0.5),
                    (a["generator_enable"], 1.0),
                    (a["battery_power"], -2.5),
                    (b["b_zone1_airflow"], 0.75),
                    (b["b_battery_power"], 1.5),
                ]
                assert await tr.write_many(cmds, 1.0) == {p.name: None for p, _ in cmds}
                assert tr.counters["wpm"] == 2 and tr.counters["write"] == 0  # one request per device
                assert [server.commanded(p.name) for p, _ in cmds] == [0.5, 1.0, -2.5, 0.75, 1.5]
                assert server.priority_array("battery_power")[7] == -2.5  # at the point's priority
                # a refused point in the middle: before it done, it refused, after it written one by one
                ro = replace(a["battery_soc"], writable=True, priority=8)
                ghost = replace(a["zone1_airflow"], name="ghost", object_instance=99)
                res = await tr.write_many(
                    [
                        (a["zone1_airflow"], 0.25),
                        (ro, 50.0),
                        (a["battery_power"], 3.0),
                        (ghost, 1.0),
                        (a["generator_enable"], 0.0),
                    ],
                    1.0,
                )
                assert res["zone1_airflow"] is None and res["battery_power"] is None
                assert res["generator_enable"] is None
                assert res["battery_soc"].reason == "refused" and "write-access-denied" in res["battery_soc"].detail
                assert res["ghost"].reason == "unknown"
                assert server.commanded("zone1_airflow") == 0.25 and server.commanded("battery_power") == 3.0
                assert server.commanded("generator_enable") == 0.0 and server.value("battery_soc") == 62.5
                # relinquish many (None), a dead device on the side
                res = await tr.write_many([(a["zone1_airflow"], None), (a["battery_power"], None), (dead, 0.5)], 0.3)
                assert res["zone1_airflow"] is None and res["battery_power"] is None
                assert res["dead_airflow"].reason == "timeout"
                assert server.commanded("zone1_airflow") is None and server.commanded("battery_power") is None
                # the contract's default (concurrent writes) gives the same outcome
                res = await Transport.write_many(tr, [(a["zone1_airflow"], 0.125), (ro, 1.0)], 1.0)
                assert res["zone1_airflow"] is None and res["battery_soc"].reason == "refused"
                assert server.commanded("zone1_airflow") == 0.125
        finally:
            await server.stop()

    run(body())


def test_write_many_falls_back_to_write_property():
    pts = by_name(points("127.0.0.52:47952"))

    async def body():
        server = BACnetServer(list(pts.values()), initial=INITIAL, wpm=False)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                for v in (0.5, 0.625):
                    res = await tr.write_many([(pts["zone1_airflow"], v), (pts["battery_power"], 2 * v)], 1.0)
                    assert res == {"zone1_airflow": None, "battery_power": None}
                    assert server.commanded("zone1_airflow") == v and server.commanded("battery_power") == 2 * v
                assert tr.counters["wpm_fallbacks"] == 1 and tr.counters["wpm"] == 1 and tr.counters["write"] == 4
        finally:
            await server.stop()

    run(body())


def test_write_to_a_measurement_is_refused():
    pts = by_name(points("127.0.0.34:47934"))

    async def body():
        server = BACnetServer(list(pts.values()), units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                for name in ("zone1_temperature", "battery_soc", "generator_running"):
                    p = replace(pts[name], writable=True, priority=8)
                    with pytest.raises(PointError, match=name) as err:
                        await tr.write(p, 30.0, 1.0)
                    assert err.value.reason == "refused" and "write-access-denied" in err.value.detail
                np.testing.assert_allclose(server.value("zone1_temperature"), 21.3, rtol=1e-7)
                assert server.value("battery_soc") == 62.5
                # a command point's configuration is not writable either
                cov_inc = replace(pts["zone1_airflow"], property="cov-increment", priority=None)
                with pytest.raises(PointError) as err:
                    await tr.write(cov_inc, 5.0, 1.0)
                assert err.value.reason == "refused"
        finally:
            await server.stop()

    run(body())


def test_unknown_object_and_property():
    pts = by_name(points("127.0.0.35:47935"))
    ghost = replace(pts["zone1_temperature"], name="ghost", object_instance=99)
    ghost_out = replace(pts["zone1_airflow"], name="ghost_out", object_instance=98)
    no_prop = replace(pts["generator_running"], name="bi_units", property="units")

    async def body():
        server = BACnetServer(list(pts.values()), units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                got = await tr.read([ghost, pts["zone1_temperature"], no_prop], 1.0)
                assert isinstance(got["ghost"], PointError) and got["ghost"].reason == "unknown"
                assert "unknown-object" in got["ghost"].detail
                assert got["bi_units"].reason == "unknown" and "unknown-property" in got["bi_units"].detail
                np.testing.assert_allclose(got["zone1_temperature"], 21.3, rtol=1e-7)
                only = await tr.read([ghost], 1.0)  # every object of the request unknown: an Error PDU
                assert only["ghost"].reason == "unknown"
                with pytest.raises(PointError) as err:
                    await tr.write(ghost_out, 1.0, 1.0)
                assert err.value.reason == "unknown" and err.value.point == "ghost_out"
        finally:
            await server.stop()

    run(body())


def test_timeout_against_addresses_without_device_does_not_hold_up_the_others():
    live = points("127.0.0.36:47936")
    dead = [replace(p, name=p.name + "_dead", address="127.0.0.37:47937") for p in live]
    dead2 = [replace(p, name=p.name + "_dead2", address="127.0.0.37:47938") for p in live]
    dead3 = [replace(p, name=p.name + "_dead3", address="127.0.0.37:47939") for p in live]

    async def body():
        server = BACnetServer(live, units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport() as tr:
                t0 = time.perf_counter()
                got = await tr.read(dead + live + dead2 + dead3, 0.5)
                elapsed = time.perf_counter() - t0
                assert 0.48 <= elapsed < 1.0, elapsed  # devices in parallel: one timeout, not three
                for p in dead + dead2 + dead3:
                    assert got[p.name].reason == "timeout", got[p.name]
                np.testing.assert_allclose(got["battery_soc"], 62.5)
                with pytest.raises(PointError) as err:
                    await tr.write(dead[4], 0.5, 0.2)
                assert err.value.reason == "timeout"
                assert tr.counters["timeouts"] == 4
                assert not tr._app.asap.clientTransactions  # the abandoned transactions were dropped
        finally:
            await server.stop()

    run(body())


def test_device_restart_reads_time_out_then_recover():
    pts = points("127.0.0.38:47938")

    async def body():
        server = BACnetServer(pts, units=UNITS, initial=INITIAL)
        await server.start()
        async with BACnetTransport() as tr:
            np.testing.assert_allclose((await tr.read(pts, 1.0))["battery_soc"], 62.5)
            await server.stop()
            down = await tr.read(pts, 0.2)
            assert all(isinstance(v, PointError) and v.reason == "timeout" for v in down.values()), down
            again = BACnetServer(pts, units=UNITS, initial={**INITIAL, "battery_soc": 40.0})
            await again.start()
            try:
                up = await tr.read(pts, 1.0)  # same transport, no reopening
                assert up["battery_soc"] == 40.0
                await tr.write(by_name(pts)["zone1_airflow"], 0.5, 1.0)
                assert again.commanded("zone1_airflow") == 0.5
            finally:
                await again.stop()

    run(body())


@pytest.mark.parametrize("confirmed", [False, True], ids=["unconfirmed", "confirmed"])
def test_cov_update_served_without_polling(confirmed):
    address = "127.0.0.39:47939" if confirmed else "127.0.0.40:47940"
    pts = by_name(points(address))
    temp = replace(pts["zone1_temperature"], cov=True)

    async def body():
        server = BACnetServer(list(pts.values()), units=UNITS, initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport(cov_lifetime_s=30.0, cov_confirmed=confirmed) as tr:
                first = await tr.read([temp], 1.0)  # polled, and the subscription goes out
                np.testing.assert_allclose(first["zone1_temperature"], 21.3, rtol=1e-7)
                await wait_for(lambda: tr.subscribed("zone1_temperature"))
                polls = tr.counters["rpm"]
                server.set_value("zone1_temperature", 23.5)
                await wait_for(lambda: tr._devices[address].subs["zone1_temperature"].value == 23.5)
                got = await tr.read([temp], 1.0)
                assert got["zone1_temperature"] == 23.5
                assert tr.counters["rpm"] == polls  # from the notification, no request
                assert tr.counters["cov_notifications"] >= 2  # the initial one and the change
                assert tr.last_update_s("zone1_temperature") < 0.5
                assert server.subscriptions("zone1_temperature") == [(tr.local_address, confirmed, 30)]
        finally:
            await server.stop()

    run(body())


def test_cov_staleness_visible_and_resubscribed_after_restart():
    address = "127.0.0.41:47941"
    pts = by_name(points(address))
    temp = replace(pts["zone1_temperature"], cov=True)

    async def body():
        server = BACnetServer(list(pts.values()), units=UNITS, initial=INITIAL)
        await server.start()
        # lifetime 2 s: renewed every 1 s, polled again when older than 2 s; a silence is 0.5 s
        async with BACnetTransport(cov_lifetime_s=2.0, apdu_timeout_s=0.5) as tr:
            await tr.read([temp], 1.0)
            await wait_for(lambda: tr.subscribed("zone1_temperature"))
            await asyncio.sleep(0.4)  # the value does not change: no notification, the age grows
            age = tr.last_update_s("zone1_temperature")
            assert 0.35 <= age < 1.5, age
            server.set_value("zone1_temperature", 24.0)
            await wait_for(lambda: tr.last_update_s("zone1_temperature") < 0.2)
            # the device restarts: its subscriptions are gone; the renewal re-subscribes
            await server.stop()
            restarted = BACnetServer(list(pts.values()), units=UNITS, initial={**INITIAL, "zone1_temperature": 19.0})
            await restarted.start()
            try:
                restarted.set_value("zone1_temperature", 19.5)  # nobody subscribed yet
                t0 = time.monotonic()
                await wait_for(lambda: tr._devices[address].subs["zone1_temperature"].value == 19.5, 4.0)
                assert time.monotonic() - t0 < tr.cov_renew_s + 1.0
                assert (await tr.read([temp], 1.0))["zone1_temperature"] == 19.5
                restarted.set_value("zone1_temperature", 20.25)
                await wait_for(lambda: tr._devices[address].subs["zone1_temperature"].value == 20.25)
            finally:
                await restarted.stop()
            # the device is gone for good: the renewal fails, the point is polled and times out
            await wait_for(lambda: not tr.subscribed("zone1_temperature"), 4.0)
            down = await tr.read([temp], 0.2)
            assert down["zone1_temperature"].reason == "timeout"
            assert tr.counters["subscribe_failed"] >= 1

    run(body())


def test_cov_point_of_a_silent_device_is_polled_and_resubscribed():
    """A poll of the device timed out: its COV points are polled (and time out) until it answers again,
    then re-subscribed; a renewal alone (every 15 s here) would have left them served from the cache."""
    address = "127.0.0.47:47947"
    pts = by_name(points(address))
    temp = replace(pts["zone1_temperature"], cov=True)
    soc = pts["battery_soc"]

    async def body():
        server = BACnetServer(list(pts.values()), initial=INITIAL)
        await server.start()
        async with BACnetTransport(cov_lifetime_s=30.0) as tr:
            await tr.read([temp, soc], 1.0)
            await wait_for(lambda: tr.subscribed("zone1_temperature"))
            await server.stop()
            first = await tr.read([temp, soc], 0.2)
            assert first["battery_soc"].reason == "timeout"
            np.testing.assert_allclose(first["zone1_temperature"], 21.3, rtol=1e-7)  # from the cache
            assert not tr.subscribed("zone1_temperature")  # the device may have lost it
            second = await tr.read([temp, soc], 0.2)
            assert second["zone1_temperature"].reason == "timeout"
            again = BACnetServer(list(pts.values()), initial={**INITIAL, "zone1_temperature": 17.5})
            await again.start()
            try:
                up = await tr.read([temp, soc], 1.0)
                assert up == {"zone1_temperature": 17.5, "battery_soc": 62.5}
                await wait_for(lambda: tr.subscribed("zone1_temperature") and again.subscriptions("zone1_temperature"))
                again.set_value("zone1_temperature", 18.0)
                await wait_for(lambda: tr._devices[address].subs["zone1_temperature"].value == 18.0)
            finally:
                await again.stop()

    run(body())


def test_cov_point_without_notifications_for_cov_stale_s_is_polled():
    """A device that acknowledges subscriptions but whose notifications stop arriving: past cov_stale_s
    the point is read again (a request) and re-subscribed."""
    pts = by_name(points("127.0.0.48:47948"))
    temp = replace(pts["zone1_temperature"], cov=True)

    async def body():
        server = BACnetServer(list(pts.values()), initial=INITIAL)
        await server.start()
        try:
            async with BACnetTransport(cov_lifetime_s=30.0, cov_stale_s=0.3) as tr:
                await tr.read([temp], 1.0)
                await wait_for(lambda: tr.subscribed("zone1_temperature"))
                polls = tr.counters["rpm"]
                await tr.read([temp], 1.0)
                assert tr.counters["rpm"] == polls  # fresh: from the notification
                server._apps[server.addresses[0]].cov_notification = lambda cov, apdu: None  # notifications lost
                server.set_value("zone1_temperature", 26.0)
                await asyncio.sleep(0.35)
                assert tr.last_update_s("zone1_temperature") > 0.3
                got = await tr.read([temp], 1.0)
                assert got["zone1_temperature"] == 26.0  # polled
                assert tr.counters["rpm"] == polls + 1
                assert tr.last_update_s("zone1_temperature") < 0.1
        finally:
            await server.stop()

    run(body())


def test_cov_point_on_a_device_without_cov_is_polled_and_asked_again_later():
    pts = by_name(points("127.0.0.53:47953"))
    temp = replace(pts["zone1_temperature"], cov=True)

    async def body():
        server = BACnetServer(list(pts.values()), initial=INITIAL, cov=False)
        await server.start()
        try:
            async with BACnetTransport(cov_lifetime_s=2.0) as tr:
                for k in range(10):
                    server.set_value("zone1_temperature", 20.0 + k)
                    assert (await tr.read([temp], 1.0))["zone1_temperature"] == 20.0 + k  # polled
                    await asyncio.sleep(0.02)
                assert not tr.subscribed("zone1_temperature")
                assert tr.counters["subscribe"] == 1 and tr.counters["subscribe_failed"] == 1  # not every slot
                assert tr.counters["rpm"] == 10
                await asyncio.sleep(tr.cov_renew_s)
                await tr.read([temp], 1.0)
                await wait_for(lambda: tr.counters["subscribe_failed"] == 2)  # asked again after the period
        finally:
            await server.stop()

    run(body())


async def wait_for(predicate, limit_s: float = 2.0) -> None:
    t_end = time.monotonic() + limit_s
    while not predicate():
        if time.monotonic() > t_end:
            raise AssertionError(f"condition not met within {limit_s} s")
        await asyncio.sleep(0.01)


def test_several_devices_in_one_process():
    a = points("127.0.0.42:47942", device=201)
    b = [replace(p, name="b_" + p.name, device_instance=202, address="127.0.0.43:47942") for p in a]
    c = [replace(p, name="c_" + p.name, device_instance=203, address="127.0.0.42:47943") for p in a]

    async def body():
        units = {**UNITS, **{"b_" + k: v for k, v in UNITS.items()}, **{"c_" + k: v for k, v in UNITS.items()}}
        initial = {"zone1_temperature": 20.0, "b_zone1_temperature": 21.0, "c_zone1_temperature": 22.0}
        server = BACnetServer(a + b + c, units=units, initial=initial)
        await server.start()
        try:
            assert sorted(server.addresses) == ["127.0.0.42:47942", "127.0.0.42:47943", "127.0.0.43:47942"]
            async with BACnetTransport() as tr:
                got = await tr.read(a + b + c, 1.0)
                assert [got[n] for n in ("zone1_temperature", "b_zone1_temperature", "c_zone1_temperature")] == [
                    20.0,
                    21.0,
                    22.0,
                ]
                await tr.write(by_name(b)["b_zone1_airflow"], 0.625, 1.0)
                assert server.commanded("b_zone1_airflow") == 0.625
                assert server.commanded("zone1_airflow") is None
                # which device answers where, and how each is doing
                assert await tr.identify("127.0.0.43:47942", 1.0) == 202
                assert await tr.identify("127.0.0.42:47943", 1.0) == 203
                with pytest.raises(PointError) as err:
                    await tr.identify("127.0.0.43:47943", 0.2)
                assert err.value.reason == "timeout" and err.value.point == "127.0.0.43:47943"
                status = tr.device_status()
                assert status["127.0.0.43:47943"]["answering"] is False
                assert status["127.0.0.43:47943"]["last_answer_s"] is None
                for address in server.addresses:
                    assert status[address]["answering"] and status[address]["rpm"]
                    assert 0 <= status[address]["last_answer_s"] < 2.0
        finally:
            await server.stop()

    run(body())


def test_bad_configuration_names_the_point_and_the_address(caplog):
    pts = points("127.0.0.44:47944")
    with pytest.raises(ValueError, match="'zone1_temperature'.*writable"):
        BACnetServer([replace(pts[0], writable=True)])
    with pytest.raises(ValueError, match="'zone1_temperature'.*address"):
        BACnetServer([replace(pts[0], address=None)])
    with pytest.raises(ValueError, match="'zone1_temperature'.*'nowhere:x'"):
        BACnetServer([replace(pts[0], address="nowhere:x")])
    with pytest.raises(ValueError, match="'zone1_airflow'.*priority must be in 1..16, got 17"):
        BACnetServer([replace(pts[4], priority=17)])
    with pytest.raises(ValueError, match="'zone1_temperature'.*object_type.*'multi-state-input'"):
        BACnetServer([replace(pts[0], object_type="multi-state-input")])
    with pytest.raises(ValueError, match="'outdoor_temperature'.*same object as point 'zone1_temperature'"):
        BACnetServer([pts[0], replace(pts[1], object_instance=1)])
    with pytest.raises(ValueError, match="'zone1_temperature'.*units 'furlongs'"):
        BACnetServer(pts, units={"zone1_temperature": "furlongs"})
    with pytest.raises(KeyError, match="nonexistent"):
        BACnetServer(pts, initial={"nonexistent": 1.0})

    async def body():
        server = BACnetServer(pts)
        await server.start()
        try:
            with pytest.raises(OSError, match="127.0.0.44:47944"):  # the address is taken
                await BACnetServer(points("127.0.0.44:47944", device=7)).start()
            with pytest.raises(KeyError, match="nonexistent"):
                server.set_value("nonexistent", 1.0)
            async with BACnetTransport() as tr:
                with pytest.raises(ValueError, match="'zone1_temperature'.*object_instance"):
                    await tr.read([replace(pts[0], object_instance=None)], 1.0)
        finally:
            await server.stop()
        # not a local address: OSError naming it
        with pytest.raises(OSError, match="192.0.2.1:47944"):
            await BACnetServer(points("192.0.2.1:47944")).start()

    run(body())


def test_stop_releases_the_sockets():
    address = ("127.0.0.45", 47945)
    pts = points(f"{address[0]}:{address[1]}")

    async def body():
        server = BACnetServer(pts)
        await server.start()
        tr = BACnetTransport("127.0.0.45:0")
        await tr.open()
        local = tr.local_address
        await tr.close()
        await server.stop()
        await tr.close()  # idempotent
        await server.stop()
        for host, port in (address, (local.split(":")[0], int(local.split(":")[1]))):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind((host, port))  # would raise EADDRINUSE if a socket were left open

    run(body())


def test_shutdown_with_work_in_flight_is_clean(caplog):
    """Stopping a device right after a change with a confirmed subscriber, a client that leaves without
    unsubscribing, closing the transport while a read waits: no error in the loop, nothing left running,
    the waiting read reports its point ``disconnected``."""
    pts = by_name(points("127.0.0.46:47946"))
    temp = replace(pts["zone1_temperature"], cov=True)
    dead = replace(pts["battery_soc"], name="dead", address="127.0.0.46:47947")

    async def body():
        server = BACnetServer(list(pts.values()), initial=INITIAL)
        await server.start()
        async with BACnetTransport(cov_confirmed=True, cov_lifetime_s=10.0) as tr:
            await tr.read([temp], 1.0)
            await wait_for(lambda: tr.subscribed("zone1_temperature"))
            server.set_value("zone1_temperature", 30.0)
            await server.stop()  # the notification is already queued: it still goes out
            await wait_for(lambda: tr._devices[temp.address].subs["zone1_temperature"].value == 30.0)
        server = BACnetServer(list(pts.values()), initial=INITIAL)
        await server.start()
        try:
            tr = BACnetTransport(cov_confirmed=True, cov_lifetime_s=10.0, apdu_timeout_s=0.3)
            await tr.open()
            await tr.read([temp], 1.0)
            await wait_for(lambda: server.subscriptions("zone1_temperature"))

            async def gone(*_args):  # the client vanishes without unsubscribing
                return None

            tr._unsubscribe = gone
            await tr.close()
            server.set_value("zone1_temperature", 31.0)  # a confirmed notification nobody acknowledges
            await asyncio.sleep(0.5)
        finally:
            await server.stop()
        tr = BACnetTransport()
        await tr.open()
        waiting = asyncio.create_task(tr.read([dead], 5.0))
        await asyncio.sleep(0.1)
        await tr.close()
        got = await waiting
        assert got["dead"].reason == "disconnected"

    with caplog.at_level(logging.WARNING):
        run(body())
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text


def test_bench_bacnet_smoke(capsys, monkeypatch):
    """The benchmark's entry point with a tiny budget: its JSON line carries the figures, no errors."""
    import importlib
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))  # the device process too
    bench = importlib.import_module("bench_bacnet")
    out = bench.main(["--slots", "3", "--warmup", "1", "--port", "47990", "--configs", "rpm_wpm"])
    assert out["read_points"] == 19 and out["write_points"] == 9
    assert out["rpm_wpm_errors"] == 0 and out["rpm_wpm_requests_per_slot"] == 2.0
    assert 0 < out["rpm_wpm_slot_p50_ms"] < 1000
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith('{"bench": "bacnet"')
