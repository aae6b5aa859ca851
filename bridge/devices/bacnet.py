"""BACnet/IP for cotwin's building interfaces, on bacpypes3: a client (:class:`BACnetTransport`) for the
plant adapter and a server (:class:`BACnetServer`) for the twin as a device.

Both speak *device values* (see :mod:`bridge.devices.base`): the present-value of an analog object in its
engineering units (a BACnet ``Real``, that is an IEEE 754 single: a value read back carries about seven
significant digits, e.g. 21.3 C comes back as 21.2999992), and 1.0 / 0.0 for a binary object's
``active`` / ``inactive``.

Objects served and read: ``analog-input``, ``analog-output``, ``analog-value``, ``binary-input``,
``binary-output``, ``binary-value``. A writable point must be a commandable object (``analog-output``,
``analog-value``, ``binary-output``, ``binary-value``): a 16-slot priority array (slot 1 highest) and a
relinquish default; its present-value is the highest-priority non-null slot, or the relinquish default
when every slot is null.

The client
----------
- ``read`` groups the points by device address and reads each device with ReadPropertyMultiple (at most
  ``rpm_max_points`` per request), the devices concurrently; a device that rejects ReadPropertyMultiple
  is read with one ReadProperty per point (concurrently) from then on.
- A failed point maps to a :class:`~bridge.devices.base.PointError`: ``unknown`` (no such object or
  property on the device), ``refused`` (any other BACnet error, reject or abort), ``timeout`` (no answer
  within ``timeout_s``), ``decode`` (a value that is not a number), ``disconnected`` (the socket failed).
- ``write`` writes the present-value at ``point.priority``; ``relinquish`` writes null at that priority
  (a point without a priority has no slot: nothing is sent). ``write_many`` sends one
  WritePropertyMultiple per device (values or nulls), each point getting its own outcome; a device that
  rejects the service is written with WriteProperty from then on.
- Points with ``cov=True`` are subscribed (SubscribeCOV, confirmed or not, with a lifetime renewed every
  half lifetime); ``read`` then returns the last notified value without a request. The device notifies
  on each change beyond its COV increment *and on each renewal*, so a healthy COV point is never older
  than the renewal period: :meth:`BACnetTransport.last_update_s` says how old a point's value is (COV
  or poll). A COV point older than ``cov_stale_s``, or whose device stopped answering (a poll timed out,
  a renewal failed), is polled again and re-subscribed as soon as its device answers.
- A device that restarts loses its subscriptions: reads of it time out while it is down, then recover
  without reopening the transport, and its COV points are re-subscribed.
- ``identify`` reads a device's instance (to check a map against a site), ``read_units`` the analog
  points' engineering units, ``device_status`` and ``counters`` feed the adapter's diagnostics.

The server
----------
One bacpypes3 application per device address (several may run in one process, on different loopback
addresses ``127.0.0.2``, ``127.0.0.3``... or ports). Measurements (points not writable) refuse every
write with ``property: write-access-denied``; command points accept writes of present-value only.

Around bacpypes3 (0.0.110): cotwin binds each socket itself without SO_REUSEPORT (two devices on one
address fail at start instead of sharing datagrams); the server answers a WritePropertyMultiple that
fails (bacpypes3 raises its error past its own handlers, the client would hear nothing) and the wildcard
device instance 4194303 (bacpypes3 answers unknown-object).

Loopback note: bacpypes3 short-circuits a request sent to any ``127.x.x.x`` address *on its own port* to
itself, so on one host the client must not bind the devices' port (the default ``127.0.0.1:0`` takes an
ephemeral one).
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Any

from bacpypes3.apdu import (
    AbortPDU,
    AbortReason,
    ErrorRejectAbortNack,
    ReadPropertyMultipleACK,
    ReadPropertyMultipleRequest,
    ReadPropertyRequest,
    RejectPDU,
    RejectReason,
    SubscribeCOVRequest,
    WritePropertyMultipleError,
    WritePropertyMultipleRequest,
    WritePropertyRequest,
)
from bacpypes3.app import Application
from bacpypes3.appservice import ApplicationServiceAccessPoint
from bacpypes3.basetypes import (
    BinaryPV,
    EngineeringUnits,
    ObjectType,
    PropertyIdentifier,
    PropertyReference,
    PropertyValue,
    ReadAccessSpecification,
    WriteAccessSpecification,
)
from bacpypes3.comm import bind
from bacpypes3.constructeddata import SequenceOf
from bacpypes3.errors import ExecutionError
from bacpypes3.ipv4.app import NormalApplication
from bacpypes3.ipv4.link import NormalLinkLayer
from bacpypes3.local.analog import AnalogInputObject, AnalogOutputObject, AnalogValueObject, AnalogValueObjectCmd
from bacpypes3.local.binary import BinaryInputObject, BinaryOutputObject, BinaryValueObject
from bacpypes3.local.cmd import Commandable
from bacpypes3.local.device import DeviceObject
from bacpypes3.netservice import NetworkServiceAccessPoint, NetworkServiceElement
from bacpypes3.pdu import Address, IPv4Address
from bacpypes3.primitivedata import Null, ObjectIdentifier, Real
from bacpypes3.vendor import get_vendor_info

from .base import DevicePoint, DeviceServer, PointError, Transport

__all__ = ["BACnetServer", "BACnetTransport", "OBJECT_TYPES", "COMMANDABLE_TYPES"]

log = logging.getLogger(__name__)

OBJECT_TYPES = ("analog-input", "analog-output", "analog-value", "binary-input", "binary-output", "binary-value")
"""Object types served and read (bacpypes3 spelling)."""
COMMANDABLE_TYPES = ("analog-output", "analog-value", "binary-output", "binary-value")
"""Object types that may carry a writable point (a priority array and a relinquish default)."""
_BINARY = ("binary-input", "binary-output", "binary-value")
_MAX_INSTANCE = 4194302  # 22 bits; 4194303 is the wildcard
_PRESENT_VALUE = PropertyIdentifier("present-value")
_VENDOR = get_vendor_info(0)  # ASHRAE's standard objects: how values decode


# --------------------------------------------------------------------------------------------------
# validation and value conversion, shared by client and server


def _address(point_name: str, address: str | None) -> IPv4Address:
    """Parse ``host:port`` (IPv4); ValueError naming the point and the address."""
    if not address:
        raise ValueError(f"point {point_name!r}: BACnet address missing (host:port)")
    try:
        addr = Address(address)
    except Exception as exc:  # bacpypes3 raises ValueError or ipaddress errors
        raise ValueError(f"point {point_name!r}: address {address!r} is not an IPv4 host:port ({exc})") from None
    if not isinstance(addr, IPv4Address):
        raise ValueError(f"point {point_name!r}: address {address!r} is not an IPv4 host:port")
    return addr


def check_point(point: DevicePoint) -> None:
    """Raise ValueError naming the point and the field when it cannot be a BACnet point."""
    n = point.name
    _address(n, point.address)
    if point.object_type not in OBJECT_TYPES:
        raise ValueError(
            f"point {n!r}: object_type must be one of {', '.join(OBJECT_TYPES)}, got {point.object_type!r}"
        )
    if point.object_instance is None or not 0 <= point.object_instance <= _MAX_INSTANCE:
        raise ValueError(f"point {n!r}: object_instance must be in 0..{_MAX_INSTANCE}, got {point.object_instance!r}")
    if point.device_instance is not None and not 0 <= point.device_instance <= _MAX_INSTANCE:
        raise ValueError(f"point {n!r}: device_instance must be in 0..{_MAX_INSTANCE}, got {point.device_instance!r}")
    if point.priority is not None and not 1 <= point.priority <= 16:
        raise ValueError(f"point {n!r}: priority must be in 1..16, got {point.priority!r}")
    try:
        PropertyIdentifier(point.property)
    except Exception:
        raise ValueError(f"point {n!r}: property {point.property!r} is not a BACnet property identifier") from None


def _object_id(point: DevicePoint) -> ObjectIdentifier:
    return ObjectIdentifier((point.object_type, point.object_instance))


def _encode(point: DevicePoint, value: float) -> Real | BinaryPV:
    """A device value as the BACnet primitive of the point's present-value."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"point {point.name!r}: value must be a finite number, got {value!r}")
    if point.object_type in _BINARY:
        return BinaryPV("active" if value else "inactive")
    return Real(float(value))


def _decode(value: Any) -> float:
    """A present-value (Real, BinaryPV, Unsigned, Boolean...) as a float; TypeError otherwise."""
    if isinstance(value, BinaryPV):
        return 1.0 if value == BinaryPV.active else 0.0
    if isinstance(value, bool | int | float):  # Real, Double, Unsigned, Integer, Boolean, Enumerated
        return float(value)
    raise TypeError(f"{type(value).__name__} {value!r} is not a number")


# --------------------------------------------------------------------------------------------------
# the server


class _Measurement:
    """Mix-in: the object refuses every write from the network (a measurement is the device's own)."""

    async def write_property(self, attr, value, index=None, priority=None):  # noqa: ARG002
        raise ExecutionError(errorClass="property", errorCode="writeAccessDenied")


class _Command:
    """Mix-in: only present-value may be written (at a priority); the rest is configuration."""

    async def write_property(self, attr, value, index=None, priority=None):
        if PropertyIdentifier(attr) != _PRESENT_VALUE:
            raise ExecutionError(errorClass="property", errorCode="writeAccessDenied")
        return await super().write_property(attr, value, index, priority)


class _AI(_Measurement, AnalogInputObject):
    pass


class _AOMeasured(_Measurement, AnalogOutputObject):
    pass


class _AO(_Command, AnalogOutputObject):
    pass


class _AVMeasured(_Measurement, AnalogValueObject):
    pass


class _AV(_Command, AnalogValueObjectCmd):
    pass


class _BI(_Measurement, BinaryInputObject):
    pass


class _BOMeasured(_Measurement, BinaryOutputObject):
    pass


class _BO(_Command, BinaryOutputObject):
    pass


class _BVMeasured(_Measurement, BinaryValueObject):
    pass


class _BV(_Command, Commandable, BinaryValueObject):
    pass


_CLASSES = {  # (object type, writable) -> class
    ("analog-input", False): _AI,
    ("analog-output", False): _AOMeasured,
    ("analog-output", True): _AO,
    ("analog-value", False): _AVMeasured,
    ("analog-value", True): _AV,
    ("binary-input", False): _BI,
    ("binary-output", False): _BOMeasured,
    ("binary-output", True): _BO,
    ("binary-value", False): _BVMeasured,
    ("binary-value", True): _BV,
}


def _bind_udp(address: IPv4Address, what: str) -> socket.socket:
    """A bound, non-blocking UDP socket (no SO_REUSEPORT: a second binder of the same address fails
    here instead of silently sharing its datagrams); OSError naming the address."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        sock.bind(address.addrTuple)
    except OSError as exc:
        sock.close()
        host, port = address.addrTuple
        raise OSError(exc.errno, f"{what}: cannot bind BACnet/IP {host}:{port}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


class _App(NormalApplication):
    """bacpypes3's NormalApplication on a socket bound by cotwin (its own constructor binds with
    SO_REUSEPORT, so that two devices on one address would silently share datagrams)."""

    def __init__(self, device_object: DeviceObject, local_address: IPv4Address, sock: socket.socket):
        Application.__init__(self)
        self.asap = ApplicationServiceAccessPoint(device_object, self.device_info_cache)
        self.nsap = NetworkServiceAccessPoint()
        self.nse = NetworkServiceElement()
        bind(self.nse, self.nsap)
        bind(self, self.asap, self.nsap)
        self.normal = NormalLinkLayer(local_address, bind_socket=sock)
        self.nsap.bind(self.normal, address=local_address)
        self.add_object(device_object)

    def get_object_id(self, objid: Any) -> Any:
        """The wildcard device instance 4194303 names this device (bacpypes3 compares the wildcard with a
        tuple that never equals an ObjectIdentifier, so that it answers unknown-object)."""
        if self.device_object is not None and objid[0] == ObjectType.device and objid[1] == _MAX_INSTANCE + 1:
            return self.device_object
        return super().get_object_id(objid)

    async def do_WritePropertyMultipleRequest(self, apdu: Any) -> None:
        """bacpypes3 raises its WritePropertyMultipleError past the application's handlers (it is no
        ExecutionError), so that the client would get no answer at all: answer it here."""
        try:
            await super().do_WritePropertyMultipleRequest(apdu)
        except WritePropertyMultipleError as err:
            await self.response(
                WritePropertyMultipleError(
                    errorType=err.errorType, firstFailedWriteAttempt=err.firstFailedWriteAttempt, context=apdu
                )
            )


async def _open_app(device: DeviceObject, address: IPv4Address, what: str) -> NormalApplication:
    """A bacpypes3 application bound to ``address``, ready to send (its datagram endpoint is up)."""
    sock = _bind_udp(address, what)
    host, port = sock.getsockname()
    app = _App(device, IPv4Address(f"{host}:{port}"), sock)
    ready = getattr(app.normal.server, "_local_transport_ready", None)
    if ready is not None:  # bacpypes3 creates the endpoint in a task; wait for it
        await asyncio.wait_for(ready.wait(), 5.0)
    return app


async def _shut_app(app: NormalApplication, client: bool) -> None:
    """Close the application's socket and end everything it left behind: COV subscriptions (no new
    notification), the datagrams already queued (sent before the socket closes), the transactions' timers
    (no retry after), the outstanding requests (a client's fail with OSError, so that a read still waiting
    reports its points ``disconnected``; a server's, its confirmed notifications, resolve with None, which
    bacpypes3's callback reads as done)."""
    for detection in list(app._cov_detections.values()):
        for sub in list(detection.cov_subscriptions):
            sub.cancel_subscription()
    app._cov_detections.clear()
    for _ in range(3):  # app.request sends from a task: let those run while the socket is open
        await asyncio.sleep(0)
    for tr in list(app.asap.clientTransactions) + list(app.asap.serverTransactions):
        tr.stop_timer()
    app.asap.clientTransactions.clear()
    app.asap.serverTransactions.clear()
    for requests in list(app._requests.values()):
        for _apdu, fut in list(requests):
            if fut.done():
                continue
            if client:
                fut.set_exception(ConnectionAbortedError("BACnet transport closed"))
            else:
                fut.set_result(None)
    app.close()
    await asyncio.sleep(0)  # let the transport run connection_lost


@dataclass
class _Served:
    point: DevicePoint
    obj: Any
    app_key: str


class BACnetServer(DeviceServer):
    """BACnet/IP device(s) serving points (the twin as a device).

    Points are grouped by ``point.address``; each address is one BACnet device whose instance is the
    points' ``device_instance`` (they must agree) and whose object name is ``f"{name}-{instance}"``.
    Each point is one object named after the point, with ``point.object_type``/``object_instance``;
    analog objects carry ``units`` (the point's entry in ``units``, a bacpypes3 engineering-units
    name such as ``degrees-celsius``, ``kilowatts``, ``percent``; ``no-units`` by default) and a COV
    increment (``cov_increment``, in the point's units; 0: every change is notified).

    Parameters
    ----------
    points
        The points to serve. Measurements (``writable=False``) refuse writes from the network; writable
        points must be commandable object types (``COMMANDABLE_TYPES``) and serve present-value only.
    units
        Engineering units of each analog point by name (bacpypes3 spelling), e.g.
        ``{"zone1_temperature": "degrees-celsius"}``.
    initial
        Initial device values by name (measurements' present-value, commands' relinquish default);
        0.0 for the others.
    cov_increment
        COV increment of the analog objects by name (a change smaller than this is not notified);
        0.0 for the others. [point's units]
    name
        Prefix of the device objects' names.
    rpm
        Serve ReadPropertyMultiple (False mimics the small controllers that answer ReadProperty only).
    wpm
        Serve WritePropertyMultiple (False: WriteProperty only).
    cov
        Accept COV subscriptions (False: SubscribeCOV is rejected, as by devices without COV).
    """

    def __init__(
        self,
        points: list[DevicePoint],
        *,
        units: dict[str, str] | None = None,
        initial: dict[str, float] | None = None,
        cov_increment: dict[str, float] | None = None,
        name: str = "cotwin",
        rpm: bool = True,
        wpm: bool = True,
        cov: bool = True,
    ):
        units, initial, cov_increment = dict(units or {}), dict(initial or {}), dict(cov_increment or {})
        names = {p.name for p in points}
        for label, table in (("units", units), ("initial", initial), ("cov_increment", cov_increment)):
            unknown = sorted(set(table) - names)
            if unknown:
                raise KeyError(f"BACnetServer {label} names unknown points: {', '.join(unknown)}")
        self._devices: dict[str, tuple[IPv4Address, int]] = {}  # address -> (parsed, device instance)
        self._objects: dict[str, list[DevicePoint]] = defaultdict(list)
        seen: dict[tuple[str, str, int], str] = {}
        for p in points:
            check_point(p)
            if p.property != "present-value":
                raise ValueError(f"point {p.name!r}: the server serves present-value only, got {p.property!r}")
            if p.device_instance is None:
                raise ValueError(f"point {p.name!r}: device_instance missing")
            if p.writable and p.object_type not in COMMANDABLE_TYPES:
                raise ValueError(
                    f"point {p.name!r}: a writable point must be one of {', '.join(COMMANDABLE_TYPES)}, "
                    f"got {p.object_type!r}"
                )
            if p.name in (q.name for qs in self._objects.values() for q in qs):
                raise ValueError(f"point {p.name!r}: duplicate point name")
            addr = _address(p.name, p.address)
            key = str(addr)
            if key in self._devices and self._devices[key][1] != p.device_instance:
                raise ValueError(
                    f"point {p.name!r}: device_instance {p.device_instance} differs from "
                    f"{self._devices[key][1]} of the other points at {key}"
                )
            self._devices[key] = (addr, p.device_instance)
            oid = (key, p.object_type, p.object_instance)
            if oid in seen:
                raise ValueError(
                    f"point {p.name!r}: same object as point {seen[oid]!r} "
                    f"({p.object_type},{p.object_instance} at {key})"
                )
            seen[oid] = p.name
            if p.name in units:
                try:
                    EngineeringUnits(units[p.name])
                except Exception:
                    raise ValueError(
                        f"point {p.name!r}: units {units[p.name]!r} is not a BACnet engineering unit"
                    ) from None
            self._objects[key].append(p)
        for i, (key, (_addr, inst)) in enumerate(self._devices.items()):
            for j, (key2, (_a2, inst2)) in enumerate(self._devices.items()):
                if j > i and inst == inst2:
                    log.warning("BACnet devices at %s and %s share device instance %d", key, key2, inst)
        self._units, self._initial, self._cov_increment = units, initial, cov_increment
        self._name, self._rpm, self._wpm, self._cov = name, rpm, wpm, cov
        self._apps: dict[str, NormalApplication] = {}
        self._served: dict[str, _Served] = {}

    @property
    def addresses(self) -> list[str]:
        """The devices' addresses (``host:port``)."""
        return list(self._devices)

    def _make_object(self, p: DevicePoint) -> Any:
        cls = _CLASSES[(p.object_type, p.writable)]
        v = float(self._initial.get(p.name, 0.0))
        kwargs: dict[str, Any] = dict(
            objectIdentifier=_object_id(p),
            objectName=p.name,
            statusFlags=[0, 0, 0, 0],
            eventState="normal",
            outOfService=False,
        )
        if p.object_type in _BINARY:
            pv = BinaryPV("active" if v else "inactive")
            kwargs.update(presentValue=pv)
            if p.object_type != "binary-value":
                kwargs.update(polarity="normal")
            if p.writable:
                kwargs.update(relinquishDefault=pv)
        else:
            kwargs.update(
                presentValue=v,
                units=EngineeringUnits(self._units.get(p.name, "no-units")),
                covIncrement=float(self._cov_increment.get(p.name, 0.0)),
            )
            if p.writable:
                kwargs.update(relinquishDefault=v)
        return cls(**kwargs)

    async def start(self) -> None:
        """Bind every device's address and serve; OSError naming the address when one cannot be bound
        (the devices bound before it are stopped again)."""
        if self._apps:
            raise RuntimeError("BACnetServer already started")
        try:
            for key, (addr, inst) in self._devices.items():
                device = DeviceObject(
                    objectIdentifier=("device", inst), objectName=f"{self._name}-{inst}", vendorIdentifier=999
                )
                app = await _open_app(device, addr, f"BACnet device {inst}")
                if not self._rpm:
                    app.do_ReadPropertyMultipleRequest = None  # the app rejects: unrecognized-service
                if not self._wpm:
                    app.do_WritePropertyMultipleRequest = None
                if not self._cov:
                    app.do_SubscribeCOVRequest = None
                self._apps[key] = app
                for p in self._objects[key]:
                    obj = self._make_object(p)
                    app.add_object(obj)
                    self._served[p.name] = _Served(p, obj, key)
                log.info("BACnet device %d at %s serves %d points", inst, key, len(self._objects[key]))
        except BaseException:
            await self.stop()
            raise

    def _get(self, name: str) -> _Served:
        try:
            return self._served[name]
        except KeyError:
            if not self._apps:
                raise RuntimeError("BACnetServer not started") from None
            raise KeyError(f"BACnetServer has no point {name!r}") from None

    def set_value(self, name: str, value: float) -> None:
        """Set a measurement's present-value (subscribers get a COV notification when it moves by the COV
        increment); for a command point, set its relinquish default (the present-value when every slot is
        relinquished). KeyError for an unknown name, ValueError for a value that is not finite."""
        s = self._get(name)
        v = _encode(s.point, value)
        if s.point.writable:
            s.obj.relinquishDefault = v
            s.obj.recalculating()
        else:
            s.obj.presentValue = v

    def value(self, name: str) -> float:
        """A point's present-value as a client reads it."""
        return _decode(self._get(name).obj.presentValue)

    def priority_array(self, name: str) -> list[float | None]:
        """A command point's 16 slots (index 0 is priority 1), None for a relinquished slot."""
        s = self._get(name)
        if not s.point.writable:
            raise ValueError(f"point {name!r} is not a command point (no priority array)")
        return [None if pv.null is not None else _decode(getattr(pv, pv._choice)) for pv in s.obj.priorityArray]

    def commanded(self, name: str) -> float | None:
        """The effective commanded value of a command point: its highest-priority non-null slot, None when
        every slot is relinquished (the relinquish default is *not* returned: nobody commands the point).
        ValueError for a measurement."""
        for v in self.priority_array(name):
            if v is not None:
                return v
        return None

    def subscriptions(self, name: str) -> list[tuple[str, bool, int]]:
        """The COV subscriptions to a point: ``(client host:port, confirmed, lifetime [s])`` each."""
        s = self._get(name)
        detection = self._apps[s.app_key]._cov_detections.get(s.obj.objectIdentifier)
        if detection is None:
            return []
        return [(str(c.client_addr), bool(c.confirmed), int(c.lifetime)) for c in detection.cov_subscriptions]

    async def stop(self) -> None:
        """Stop serving: cancel subscriptions and timers, release the sockets. Idempotent."""
        apps, self._apps = self._apps, {}
        self._served.clear()
        for app in apps.values():
            await _shut_app(app, client=False)


# --------------------------------------------------------------------------------------------------
# the client


class _RPMRefused(Exception):
    """The device does not serve ReadPropertyMultiple."""


def _classify(point: str, exc: BaseException, address: str) -> PointError:
    """A bacpypes3 error/reject/abort (or a socket error) as a PointError."""
    if isinstance(exc, AbortPDU):
        reason = exc.apduAbortRejectReason
        if reason == AbortReason.noResponse:
            return PointError(point, "timeout", f"no answer from {address}")
        return PointError(point, "refused", f"abort from {address}: {reason}")
    if isinstance(exc, RejectPDU):
        return PointError(point, "refused", f"reject from {address}: {exc.apduAbortRejectReason}")
    if isinstance(exc, TimeoutError):
        return PointError(point, "timeout", f"no answer from {address}")
    if isinstance(exc, OSError):
        return PointError(point, "disconnected", f"{address}: {exc}")
    cls, code = getattr(exc, "errorClass", None), getattr(exc, "errorCode", None)
    if cls is not None:
        return _classify_error(point, cls, code, address)
    return PointError(point, "refused", f"{address}: {exc!r}")


def _classify_error(point: str, error_class: Any, error_code: Any, address: str) -> PointError:
    detail = f"{address}: {error_class}: {error_code}"
    if str(error_code) in ("unknown-object", "unknown-property"):
        return PointError(point, "unknown", detail)
    return PointError(point, "refused", detail)


class _Subscription:
    """One COV subscription of the transport (bacpypes3 delivers notifications to ``put``)."""

    def __init__(self, point: DevicePoint, address: IPv4Address, proc_id: int):
        self.point = point
        self.address = address
        self.monitored_object_identifier = _object_id(point)
        self.proc_id = proc_id
        self.active = False  # the device acknowledged the subscription and has not been lost since
        self.value: float | None = None  # last notified present-value [device units]
        self.t_value: float | None = None  # monotonic time of that notification [s]
        self.t_subscribed = -math.inf  # monotonic time of the last acknowledged (re)subscription [s]
        self.notifications = 0
        self.pending = False  # a (re)subscription is on its way
        self.retry_at = -math.inf  # monotonic time before which a refused subscription is not retried [s]
        self.on_value = None  # callback(point name, t) set by the transport

    async def put(self, property_value: Any) -> None:
        if property_value.propertyIdentifier != _PRESENT_VALUE or not (self.active or self.pending):
            return  # a late notification of a subscription given up
        cls = _VENDOR.get_object_class(self.monitored_object_identifier[0])
        try:
            self.value = _decode(property_value.value.cast_out(cls.get_property_type("presentValue")))
        except Exception as exc:  # a notification cannot take the transport down
            log.warning("COV notification of %s undecodable: %r", self.point.name, exc)
            return
        self.t_value = time.monotonic()
        self.notifications += 1
        if self.on_value is not None:
            self.on_value(self.point.name, self.t_value)


@dataclass
class _Device:
    address: IPv4Address
    rpm: bool = True
    wpm: bool = True
    last_ok: float = -math.inf  # monotonic time of the last answer [s]
    down: bool = False  # the last request got no answer
    subs: dict[str, _Subscription] = field(default_factory=dict)


class BACnetTransport(Transport):
    """A BACnet/IP client of a site's devices (the plant adapter's side).

    Parameters
    ----------
    address
        Local ``host:port`` to bind (port 0: ephemeral). See the loopback note of the module.
    device_instance
        The client's own device object instance.
    cov_lifetime_s
        Lifetime of each COV subscription; renewed every half lifetime. [s]
    cov_confirmed
        Ask for confirmed COV notifications (the device retries until acknowledged).
    cov_stale_s
        A COV point whose last notification is older than this is polled and re-subscribed; default
        twice the renewal period (the device notifies on each renewal). [s]
    apdu_timeout_s
        How long bacpypes3 keeps an unanswered request's transaction (no retries); a request is given
        up after ``min(timeout_s, apdu_timeout_s)``. [s]
    rpm_max_points
        Points per ReadPropertyMultiple request (keeps an answer within one unsegmented APDU).
    """

    def __init__(
        self,
        address: str = "127.0.0.1:0",
        *,
        device_instance: int = _MAX_INSTANCE,
        cov_lifetime_s: float = 60.0,
        cov_confirmed: bool = False,
        cov_stale_s: float | None = None,
        apdu_timeout_s: float = 3.0,
        rpm_max_points: int = 40,
    ):
        self._local = _address("transport", address)
        if not 0 <= device_instance <= _MAX_INSTANCE:
            raise ValueError(f"device_instance must be in 0..{_MAX_INSTANCE}, got {device_instance}")
        if not cov_lifetime_s >= 2.0:
            raise ValueError(f"cov_lifetime_s must be >= 2, got {cov_lifetime_s}")
        if not apdu_timeout_s > 0:
            raise ValueError(f"apdu_timeout_s must be > 0, got {apdu_timeout_s}")
        if not rpm_max_points >= 1:
            raise ValueError(f"rpm_max_points must be >= 1, got {rpm_max_points}")
        self.device_instance = device_instance
        self.cov_lifetime_s = float(cov_lifetime_s)
        self.cov_renew_s = self.cov_lifetime_s / 2.0
        """Period of the subscriptions' renewal. [s]"""
        self.cov_confirmed = cov_confirmed
        self.cov_stale_s = float(cov_stale_s) if cov_stale_s is not None else 2.0 * self.cov_renew_s
        self.apdu_timeout_s = float(apdu_timeout_s)
        self.rpm_max_points = rpm_max_points
        self._app: NormalApplication | None = None
        self._devices: dict[str, _Device] = {}
        self._t_update: dict[str, float] = {}
        self._tasks: set[asyncio.Task] = set()
        self._renewer: asyncio.Task | None = None
        self._next_proc_id = 1
        self.counters: dict[str, int] = defaultdict(int)
        """Requests and outcomes: ``rpm``, ``rp``, ``wpm``, ``write``, ``subscribe``, ``cov_notifications``,
        ``timeouts``, ``rpm_fallbacks``, ``wpm_fallbacks``, ``subscribe_failed``."""

    # ---------------------------------------------------------------- lifecycle

    async def open(self) -> None:
        """Bind the local address (OSError naming it when impossible) and start the COV renewer."""
        if self._app is not None:
            raise RuntimeError("BACnetTransport already open")
        device = DeviceObject(
            objectIdentifier=("device", self.device_instance),
            objectName=f"cotwin-adapter-{self.device_instance}",
            vendorIdentifier=999,
            apduTimeout=int(self.apdu_timeout_s * 1000),
            numberOfApduRetries=0,
        )
        self._app = await _open_app(device, self._local, "BACnet transport")
        self._renewer = asyncio.create_task(self._renew_loop(), name="bacnet-cov-renew")

    @property
    def local_address(self) -> str:
        """The bound ``host:port`` (the ephemeral port resolved)."""
        if self._app is None:
            raise RuntimeError("BACnetTransport not open")
        host, port = self._app.normal.server.local_transport.get_extra_info("sockname")[:2]
        return f"{host}:{port}"

    async def close(self) -> None:
        """Cancel the subscriptions (best effort, 0.2 s), stop the tasks and release the socket. Idempotent."""
        app = self._app
        if app is None:
            return
        if self._renewer is not None:
            self._renewer.cancel()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, *([self._renewer] if self._renewer else []), return_exceptions=True)
        self._renewer = None
        subs = [s for d in self._devices.values() for s in d.subs.values() if s.active]
        if subs:
            await asyncio.gather(*(self._unsubscribe(s, 0.2) for s in subs), return_exceptions=True)
        self._app = None
        self._devices.clear()
        await _shut_app(app, client=True)

    async def __aenter__(self) -> BACnetTransport:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ---------------------------------------------------------------- requests

    def _require_app(self) -> NormalApplication:
        if self._app is None:
            raise RuntimeError("BACnetTransport not open")
        return self._app

    def _device(self, point: DevicePoint) -> _Device:
        check_point(point)
        key = point.address
        dev = self._devices.get(key)
        if dev is None:
            addr = _address(point.name, key)
            host, port = addr.addrTuple
            lhost, lport = self._local.addrTuple
            if host.startswith("127.") and lport != 0 and port == lport:
                raise ValueError(
                    f"point {point.name!r}: device {key} is on the transport's own port {lport} on loopback "
                    "(bacpypes3 would answer it itself); bind the transport to another port"
                )
            dev = self._devices[key] = _Device(addr)
        return dev

    async def _request(self, apdu: Any, timeout_s: float) -> Any:
        """Send one confirmed request and wait at most ``timeout_s`` for its answer; an error, reject or
        abort is raised (bacpypes3's ErrorRejectAbortNack, a BaseException), a silence is TimeoutError."""
        app = self._require_app()
        fut = app.request(apdu)
        try:
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            self._forget(apdu)
            raise

    def _forget(self, apdu: Any) -> None:
        """Drop the transaction of a request given up on (else it would linger ``apdu_timeout_s``)."""
        asap = self._app.asap if self._app is not None else None
        if asap is None:
            return
        for tr in list(asap.clientTransactions):
            if tr.invokeID == apdu.apduInvokeID and tr.pdu_address == apdu.pduDestination:
                tr.stop_timer()
                asap.clientTransactions.remove(tr)
                break

    async def read(self, points: list[DevicePoint], timeout_s: float) -> dict[str, float | PointError]:
        """Read each point's device value; a point that failed maps to its PointError.

        Points are grouped by device and the devices read concurrently, so the call returns within about
        ``timeout_s`` whatever the number of devices. A subscribed COV point returns its last notified
        value without a request (see :meth:`last_update_s` for its age). ValueError (naming the point)
        for a point that is not a BACnet point.
        """
        self._require_app()
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        now = time.monotonic()
        out: dict[str, float | PointError] = {}
        groups: dict[str, list[DevicePoint]] = defaultdict(list)
        devs: dict[str, _Device] = {}
        for p in points:
            dev = devs[p.address] = self._device(p)
            if p.cov:
                sub = dev.subs.get(p.name)
                if sub is None:
                    sub = dev.subs[p.name] = self._new_subscription(p, dev)
                if sub.active and sub.value is not None and now - (sub.t_value or -math.inf) <= self.cov_stale_s:
                    out[p.name] = sub.value
                    continue
                if sub.active and sub.value is not None:
                    log.warning(
                        "COV point %s: no notification for %.1f s, polling and re-subscribing",
                        p.name,
                        now - (sub.t_value or now),
                    )
                    sub.active = False
            groups[p.address].append(p)
        if groups:
            results = await asyncio.gather(*(self._read_device(devs[a], pts, timeout_s) for a, pts in groups.items()))
            for res in results:
                out.update(res)
        # (re)subscribe COV points whose device answered
        for a, pts in groups.items():
            dev = devs[a]
            if dev.down or self._app is None:
                continue
            for p in pts:
                sub = dev.subs.get(p.name) if p.cov else None
                if sub is not None and not sub.active and not sub.pending and time.monotonic() >= sub.retry_at:
                    sub.pending = True
                    self._spawn(self._subscribe(sub, dev, timeout_s))
        return {p.name: out[p.name] for p in points}

    async def read_units(self, points: list[DevicePoint], timeout_s: float) -> dict[str, str | PointError]:
        """Each analog point's ``units`` property as bacpypes3 spells it (``degrees-celsius``), for a
        point map to check against its own units before trusting a site (binary objects have none:
        PointError ``unknown``). One ReadPropertyMultiple per device, as :meth:`read`."""
        self._require_app()
        probes = [replace(p, property="units", cov=False) for p in points]
        groups: dict[str, list[DevicePoint]] = defaultdict(list)
        for p in probes:
            self._device(p)
            groups[p.address].append(p)
        out: dict[str, str | PointError] = {}
        for res in await asyncio.gather(
            *(self._read_device(self._devices[a], ps, timeout_s, False) for a, ps in groups.items())
        ):
            for name, v in res.items():
                out[name] = v if isinstance(v, PointError) else str(EngineeringUnits(int(v)))
        return {p.name: out[p.name] for p in points}

    async def _read_device(
        self, dev: _Device, pts: list[DevicePoint], timeout_s: float, track: bool = True
    ) -> dict[str, float | PointError]:
        addr = str(dev.address)
        deadline = time.monotonic() + timeout_s
        try:
            if dev.rpm:
                try:
                    chunks = [pts[i : i + self.rpm_max_points] for i in range(0, len(pts), self.rpm_max_points)]
                    parts = await asyncio.gather(*(self._rpm(dev, c, timeout_s) for c in chunks))
                    res = {k: v for part in parts for k, v in part.items()}
                    self._answered(dev, res, track)
                    return res
                except _RPMRefused as exc:
                    log.warning(
                        "BACnet device %s refuses ReadPropertyMultiple (%s): ReadProperty from now on", addr, exc
                    )
                    dev.rpm = False
                    self.counters["rpm_fallbacks"] += 1
            remaining = max(deadline - time.monotonic(), 1e-3)
            parts = await asyncio.gather(*(self._rp(dev, p, remaining) for p in pts))
            res = dict(zip((p.name for p in pts), parts, strict=True))
            self._answered(dev, res, track)
            return res
        except TimeoutError:
            self.counters["timeouts"] += 1
            self._lost(dev)
            return {p.name: PointError(p.name, "timeout", f"no answer from {addr} within {timeout_s:g} s") for p in pts}

    def _answered(self, dev: _Device, res: dict[str, float | PointError], track: bool) -> None:
        if all(isinstance(v, PointError) and v.reason == "timeout" for v in res.values()):
            self._lost(dev)
            return
        self._alive(dev)
        now = dev.last_ok
        for name, v in res.items():
            if track and not isinstance(v, PointError):
                self._t_update[name] = now

    def _alive(self, dev: _Device) -> None:
        """The device answered (an acknowledgement or an error)."""
        if dev.down:
            log.info("BACnet device %s answers again", dev.address)
        dev.down, dev.last_ok = False, time.monotonic()

    def _lost(self, dev: _Device) -> None:
        """The device did not answer: its subscriptions may be gone (a restart), poll until it answers."""
        if not dev.down:
            log.warning("BACnet device %s does not answer", dev.address)
        dev.down = True
        for sub in dev.subs.values():
            sub.active = False

    async def _rpm(self, dev: _Device, pts: list[DevicePoint], timeout_s: float) -> dict[str, float | PointError]:
        specs = [
            ReadAccessSpecification(
                objectIdentifier=_object_id(p),
                listOfPropertyReferences=[PropertyReference(propertyIdentifier=PropertyIdentifier(p.property))],
            )
            for p in pts
        ]
        req = ReadPropertyMultipleRequest(
            listOfReadAccessSpecs=SequenceOf(ReadAccessSpecification)(specs), destination=dev.address
        )
        self.counters["rpm"] += 1
        addr = str(dev.address)
        try:
            ack = await self._request(req, timeout_s)
        except ErrorRejectAbortNack as exc:
            if isinstance(exc, RejectPDU) and exc.apduAbortRejectReason == RejectReason.unrecognizedService:
                raise _RPMRefused(f"reject {exc.apduAbortRejectReason}") from None
            if isinstance(exc, AbortPDU) and exc.apduAbortRejectReason in (
                AbortReason.segmentationNotSupported,
                AbortReason.bufferOverflow,
            ):
                raise _RPMRefused(f"abort {exc.apduAbortRejectReason}") from None
            return {p.name: _classify(p.name, exc, addr) for p in pts}
        except TimeoutError:  # a subclass of OSError: the caller maps it
            raise
        except OSError as exc:
            return {p.name: _classify(p.name, exc, addr) for p in pts}
        if not isinstance(ack, ReadPropertyMultipleACK):
            return {
                p.name: PointError(p.name, "decode", f"{addr}: unexpected answer {type(ack).__name__}") for p in pts
            }
        elements = [el for result in ack.listOfReadAccessResults for el in result.listOfResults]
        if len(elements) != len(pts):
            return {
                p.name: PointError(p.name, "decode", f"{addr}: {len(elements)} results for {len(pts)} points")
                for p in pts
            }
        out: dict[str, float | PointError] = {}
        for p, el in zip(pts, elements, strict=True):
            rr = el.readResult
            if rr.propertyAccessError is not None:
                err = rr.propertyAccessError
                out[p.name] = _classify_error(p.name, err.errorClass, err.errorCode, addr)
                continue
            out[p.name] = self._cast(p, rr.propertyValue, addr)
        return out

    async def _rp(self, dev: _Device, p: DevicePoint, timeout_s: float) -> float | PointError:
        req = ReadPropertyRequest(
            objectIdentifier=_object_id(p), propertyIdentifier=PropertyIdentifier(p.property), destination=dev.address
        )
        self.counters["rp"] += 1
        addr = str(dev.address)
        try:
            ack = await self._request(req, timeout_s)
        except TimeoutError:
            return PointError(p.name, "timeout", f"no answer from {addr} within {timeout_s:g} s")
        except (ErrorRejectAbortNack, OSError) as exc:
            return _classify(p.name, exc, addr)
        return self._cast(p, ack.propertyValue, addr)

    @staticmethod
    def _cast(p: DevicePoint, any_value: Any, addr: str) -> float | PointError:
        try:
            ptype = _VENDOR.get_object_class(ObjectType(p.object_type)).get_property_type(
                PropertyIdentifier(p.property).attr
            )
            return _decode(any_value.cast_out(ptype))
        except Exception as exc:
            return PointError(p.name, "decode", f"{addr}: {p.property}: {exc}")

    async def write(self, point: DevicePoint, value: float, timeout_s: float) -> None:
        """Write ``value`` (device units; binary: nonzero is active) to the point's property at
        ``point.priority`` (None: no priority, a commandable object takes it at 16). Returns once the device
        acknowledged; PointError otherwise (``refused`` for a read-only point). ValueError for a value that
        is not finite."""
        await self._write(point, _encode(point, value), timeout_s)

    async def relinquish(self, point: DevicePoint, timeout_s: float) -> None:
        """Write null at ``point.priority`` (the device falls back to its next slot or its relinquish
        default); a point without a priority has no slot to give back: nothing is sent."""
        if point.priority is None:
            check_point(point)
            return
        await self._write(point, Null(()), timeout_s)

    async def _write(self, point: DevicePoint, value: Any, timeout_s: float) -> None:
        dev = self._device(point)
        self._require_app()
        req = WritePropertyRequest(
            objectIdentifier=_object_id(point),
            propertyIdentifier=PropertyIdentifier(point.property),
            propertyValue=value,
            destination=dev.address,
        )
        if point.priority is not None:
            req.priority = point.priority
        self.counters["write"] += 1
        addr = str(dev.address)
        try:
            await self._request(req, timeout_s)
        except TimeoutError:
            self.counters["timeouts"] += 1
            self._lost(dev)
            raise PointError(point.name, "timeout", f"no answer from {addr} within {timeout_s:g} s") from None
        except ErrorRejectAbortNack as exc:
            err = _classify(point.name, exc, addr)
            if err.reason == "timeout":
                self._lost(dev)
            else:
                self._alive(dev)
            raise err from None
        except OSError as exc:
            raise _classify(point.name, exc, addr) from None
        self._alive(dev)

    async def write_many(
        self, commands: list[tuple[DevicePoint, float | None]], timeout_s: float
    ) -> dict[str, PointError | None]:
        """Write (value None: relinquish) several command points: one WritePropertyMultiple per device, the
        devices concurrently. Each point maps to None (done) or its PointError. A device processes a
        WritePropertyMultiple in order and stops at its first failure: the points before it are done, the
        failed one gets its error, the ones after it are written one by one. A device that rejects the
        service is written with WriteProperty (concurrently) from then on. ValueError (naming the point)
        for a value that is not finite."""
        self._require_app()
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        out: dict[str, PointError | None] = {}
        groups: dict[str, list[tuple[DevicePoint, Any]]] = defaultdict(list)
        for p, v in commands:
            self._device(p)
            if v is None and p.priority is None:
                out[p.name] = None  # no slot to give back
                continue
            groups[p.address].append((p, Null(()) if v is None else _encode(p, v)))
        for res in await asyncio.gather(
            *(self._write_device(self._devices[a], pv, timeout_s) for a, pv in groups.items())
        ):
            out.update(res)
        return {p.name: out[p.name] for p, _ in commands}

    async def _write_device(
        self, dev: _Device, pvs: list[tuple[DevicePoint, Any]], timeout_s: float
    ) -> dict[str, PointError | None]:
        async def single(p: DevicePoint, v: Any, t: float) -> PointError | None:
            try:
                await self._write(p, v, t)
            except PointError as exc:
                return exc
            return None

        async def singles(items: list[tuple[DevicePoint, Any]], t: float) -> dict[str, PointError | None]:
            done = await asyncio.gather(*(single(p, v, t) for p, v in items))
            return {p.name: r for (p, _), r in zip(items, done, strict=True)}

        if not dev.wpm or len(pvs) == 1:
            return await singles(pvs, timeout_s)
        addr = str(dev.address)
        specs = []
        for p, v in pvs:
            pv = PropertyValue(propertyIdentifier=PropertyIdentifier(p.property), value=v)
            if p.priority is not None:
                pv.priority = p.priority
            specs.append(WriteAccessSpecification(objectIdentifier=_object_id(p), listOfProperties=[pv]))
        req = WritePropertyMultipleRequest(
            listOfWriteAccessSpecs=SequenceOf(WriteAccessSpecification)(specs), destination=dev.address
        )
        self.counters["wpm"] += 1
        t0 = time.monotonic()
        try:
            await self._request(req, timeout_s)
        except TimeoutError:
            self.counters["timeouts"] += 1
            self._lost(dev)
            return {
                p.name: PointError(p.name, "timeout", f"no answer from {addr} within {timeout_s:g} s") for p, _ in pvs
            }
        except WritePropertyMultipleError as exc:
            failed = exc.firstFailedWriteAttempt
            k = next(
                (
                    i
                    for i, (p, _) in enumerate(pvs)
                    if _object_id(p) == failed.objectIdentifier
                    and (
                        failed.propertyIdentifier is None or PropertyIdentifier(p.property) == failed.propertyIdentifier
                    )
                ),
                None,
            )
            err = exc.errorType
            self._alive(dev)
            if k is None:  # a device that names no point of ours: say so on each
                return {p.name: _classify_error(p.name, err.errorClass, err.errorCode, addr) for p, _ in pvs}
            out: dict[str, PointError | None] = {p.name: None for p, _ in pvs[:k]}
            out[pvs[k][0].name] = _classify_error(pvs[k][0].name, err.errorClass, err.errorCode, addr)
            if k + 1 < len(pvs):
                out.update(await singles(pvs[k + 1 :], max(timeout_s - (time.monotonic() - t0), 1e-3)))
            return out
        except ErrorRejectAbortNack as exc:
            if isinstance(exc, RejectPDU) and exc.apduAbortRejectReason == RejectReason.unrecognizedService:
                log.warning("BACnet device %s refuses WritePropertyMultiple: WriteProperty from now on", addr)
                dev.wpm = False
                self.counters["wpm_fallbacks"] += 1
                return await singles(pvs, max(timeout_s - (time.monotonic() - t0), 1e-3))
            return {p.name: _classify(p.name, exc, addr) for p, _ in pvs}
        except OSError as exc:
            return {p.name: _classify(p.name, exc, addr) for p, _ in pvs}
        self._alive(dev)
        return {p.name: None for p, _ in pvs}

    async def identify(self, address: str, timeout_s: float) -> int:
        """The device object instance of the device at ``address`` (ReadProperty of the wildcard device's
        object-identifier), to check a map's ``device_instance`` before trusting a site; PointError (named
        after the address) otherwise."""
        self._require_app()
        probe = DevicePoint(address, address=address, object_type="analog-input", object_instance=0)
        dev = self._device(probe)
        req = ReadPropertyRequest(
            objectIdentifier=ObjectIdentifier(("device", 4194303)),
            propertyIdentifier=PropertyIdentifier("object-identifier"),
            destination=dev.address,
        )
        self.counters["rp"] += 1
        try:
            ack = await self._request(req, timeout_s)
        except (TimeoutError, ErrorRejectAbortNack, OSError) as exc:
            err = _classify(address, exc, address)
            if err.reason == "timeout":
                self._lost(dev)
            elif err.reason != "disconnected":
                self._alive(dev)
            raise err from None
        self._alive(dev)
        try:
            oid = ack.propertyValue.cast_out(ObjectIdentifier)
            return int(oid[1])
        except Exception as exc:
            raise PointError(address, "decode", f"{address}: object-identifier: {exc}") from None

    def device_status(self) -> dict[str, dict[str, Any]]:
        """Per device address: ``answering`` (it answered, and its last request did not go unanswered),
        ``last_answer_s`` (seconds since its last answer; None if never), ``rpm``/``wpm`` (it serves the
        multiple services, as far as known), ``cov_active`` (acknowledged subscriptions). For the adapter's
        diagnostics."""
        now = time.monotonic()
        return {
            key: {
                "answering": not d.down and d.last_ok > -math.inf,
                "last_answer_s": None if d.last_ok == -math.inf else now - d.last_ok,
                "rpm": d.rpm,
                "wpm": d.wpm,
                "cov_active": sum(s.active for s in d.subs.values()),
            }
            for key, d in self._devices.items()
        }

    # ---------------------------------------------------------------- COV

    def last_update_s(self, name: str) -> float | None:
        """Seconds since the point's value last arrived (a COV notification or an answered poll); None if
        it never did. A COV point on a healthy link is refreshed at least every ``cov_renew_s``."""
        t = self._t_update.get(name)
        return None if t is None else time.monotonic() - t

    def subscribed(self, name: str) -> bool:
        """Whether the point's reads are served from COV notifications: its subscription is acknowledged and
        has not been lost since, and a notification arrived."""
        for d in self._devices.values():
            sub = d.subs.get(name)
            if sub is not None and sub.active and sub.value is not None:
                return True
        return False

    def _new_subscription(self, p: DevicePoint, dev: _Device) -> _Subscription:
        app = self._require_app()
        while (dev.address, self._next_proc_id) in app._cov_contexts:
            self._next_proc_id = self._next_proc_id % ((1 << 22) - 1) + 1
        sub = _Subscription(p, dev.address, self._next_proc_id)
        self._next_proc_id = self._next_proc_id % ((1 << 22) - 1) + 1
        sub.on_value = self._notified
        app._cov_contexts[(dev.address, sub.proc_id)] = sub
        return sub

    def _notified(self, name: str, t: float) -> None:
        self._t_update[name] = t
        self.counters["cov_notifications"] += 1

    def _spawn(self, coro: Any) -> None:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _subscribe(self, sub: _Subscription, dev: _Device, timeout_s: float) -> bool:
        """(Re)subscribe; True when the device acknowledged. The device answers with a notification."""
        req = SubscribeCOVRequest(
            subscriberProcessIdentifier=sub.proc_id,
            monitoredObjectIdentifier=sub.monitored_object_identifier,
            issueConfirmedNotifications=self.cov_confirmed,
            lifetime=max(1, round(self.cov_lifetime_s)),
            destination=dev.address,
        )
        self.counters["subscribe"] += 1
        was_active = sub.active
        try:
            await self._request(req, timeout_s)
        except (TimeoutError, ErrorRejectAbortNack, OSError) as exc:
            sub.active = False
            self.counters["subscribe_failed"] += 1
            err = _classify(sub.point.name, exc, str(dev.address))
            if err.reason == "timeout":
                self._lost(dev)  # re-subscribed as soon as the device answers a poll
            else:  # the device refuses: polled, and asked again after a renewal period
                sub.retry_at = time.monotonic() + self.cov_renew_s
            log.warning("COV subscription of %s failed (%s): polled instead", sub.point.name, err)
            return False
        finally:
            sub.pending = False
        sub.active = True
        sub.t_subscribed = time.monotonic()
        if not was_active:
            log.info("COV point %s subscribed at %s (lifetime %g s)", sub.point.name, dev.address, self.cov_lifetime_s)
        return True

    async def _unsubscribe(self, sub: _Subscription, timeout_s: float) -> None:
        req = SubscribeCOVRequest(
            subscriberProcessIdentifier=sub.proc_id,
            monitoredObjectIdentifier=sub.monitored_object_identifier,
            destination=sub.address,
        )
        sub.active = False
        try:
            await self._request(req, timeout_s)
        except (TimeoutError, ErrorRejectAbortNack, OSError):
            pass

    async def _renew_loop(self) -> None:
        """Renew each active subscription every ``cov_renew_s`` (a failure marks it lost: polled until
        its device answers, then re-subscribed)."""
        tick = min(1.0, self.cov_renew_s / 4.0)
        while True:
            await asyncio.sleep(tick)
            now = time.monotonic()
            due = [
                (s, d)
                for d in self._devices.values()
                for s in d.subs.values()
                if s.active and now - s.t_subscribed >= self.cov_renew_s and not s.pending
            ]
            for s, _d in due:
                s.pending = True
            if due:
                await asyncio.gather(
                    *(self._subscribe(s, d, min(self.apdu_timeout_s, self.cov_renew_s)) for s, d in due),
                    return_exceptions=True,
                )
