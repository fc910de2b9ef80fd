"""The teleoperation device protocol: UDP, one JSON object per datagram.

Messages (robot base frame after the mapping, metres):

* ``{"type": "position", "p": [x, y, z]}`` — the handle's position in device coordinates; the
  handle goes to ``offset + scale · p`` (:class:`Mapping`; the authors' haptic setup used a
  translation and a 0.5 scale);
* ``{"type": "delta", "d": [dx, dy, dz]}`` — move the handle by ``scale · d``;
* ``{"type": "button", "name": "record" | "stop" | "discard" | "next"}``.

Anything else — not UTF-8, not JSON, not an object, an unknown type or button, a wrong number of
coordinates, a non-finite number — is ignored and counted (:attr:`UDPReceiver.malformed`); it
never stops the recorder. :func:`encode` builds valid datagrams (``scripts/teleop_send.py``).
"""

from __future__ import annotations

import json
import math
import queue
import socket
import threading
from dataclasses import dataclass, field

__all__ = ["BUTTONS", "Mapping", "Message", "parse_datagram", "encode", "UDPReceiver", "check_port_free", "play"]

BUTTONS = ("record", "stop", "discard", "next")
MAX_DATAGRAM = 4096


@dataclass(frozen=True)
class Message:
    """A parsed datagram: ``type`` is ``position`` / ``delta`` (``value`` 3 floats) or
    ``button`` (``value`` the name)."""

    type: str
    value: tuple | str


@dataclass(frozen=True)
class Mapping:
    """Device coordinates to the robot base frame: ``p_robot = offset + scale · p_device`` (m)."""

    scale: float = 1.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"--map-scale: must be a finite number > 0, got {self.scale!r}")
        if len(self.offset) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in self.offset):
            raise ValueError(f"--map-offset: expected three finite numbers (m), got {self.offset!r}")

    def position(self, p) -> tuple[float, float, float]:
        return tuple(o + self.scale * v for o, v in zip(self.offset, p))

    def delta(self, d) -> tuple[float, float, float]:
        return tuple(self.scale * v for v in d)

    def inverse(self, p) -> tuple[float, float, float]:
        """Robot base frame to device coordinates (what a device would have to send)."""
        return tuple((v - o) / self.scale for o, v in zip(self.offset, p))


def _vec3(v) -> tuple | None:
    if not isinstance(v, list) or len(v) != 3:
        return None
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        return None
    return tuple(float(x) for x in v)


def parse_datagram(data: bytes) -> Message | None:
    """The message in one datagram, or ``None`` if it is malformed."""
    if len(data) > MAX_DATAGRAM:
        return None
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(obj, dict):
        return None
    kind = obj.get("type")
    if kind == "position":
        v = _vec3(obj.get("p"))
        return None if v is None else Message("position", v)
    if kind == "delta":
        v = _vec3(obj.get("d"))
        return None if v is None else Message("delta", v)
    if kind == "button":
        name = obj.get("name")
        return Message("button", name) if name in BUTTONS else None
    return None


def encode(kind: str, value) -> bytes:
    """A datagram: ``encode("position", (x, y, z))``, ``encode("delta", ...)``, ``encode("button", "record")``."""
    if kind == "button":
        return json.dumps({"type": "button", "name": value}).encode()
    key = {"position": "p", "delta": "d"}[kind]
    return json.dumps({"type": kind, key: [float(v) for v in value]}).encode()


def check_port_free(host: str, port: int, kind: int, what: str) -> None:
    """Raise a one-line ``ValueError`` naming ``what`` if ``(host, port)`` cannot be bound."""
    s = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError as e:
        raise ValueError(f"{what}: cannot bind {host}:{port} ({e.strerror or e}); is another recorder running? "
                         "Choose another port") from None
    finally:
        s.close()


@dataclass
class UDPReceiver:
    """Listens on ``(host, port)`` in a daemon thread and queues the parsed messages; malformed
    datagrams are counted, never raised. ``port = 0`` picks a free port (see :attr:`address`)."""

    host: str = "127.0.0.1"
    port: int = 9870
    malformed: int = 0
    received: int = 0
    messages: "queue.Queue[Message]" = field(default_factory=queue.Queue)

    def __post_init__(self):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((self.host, self.port))
        except OSError as e:
            self._sock.close()
            raise ValueError(f"--udp-port: cannot bind {self.host}:{self.port} ({e.strerror or e}); is another "
                             "recorder running? Choose another port") from None
        self._sock.settimeout(0.2)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tdcr-teleop-udp", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self._sock.recvfrom(MAX_DATAGRAM + 1)
            except socket.timeout:
                continue
            except OSError:
                break
            self.received += 1
            msg = parse_datagram(data)
            if msg is None:
                self.malformed += 1
            else:
                self.messages.put(msg)

    def drain(self) -> list[Message]:
        out = []
        while True:
            try:
                out.append(self.messages.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()


def play(points, host: str = "127.0.0.1", port: int = 9870, rate_hz: float = 30.0, mapping: Mapping | None = None,
         record: bool = True, settle_s: float = 0.5, garbage_every: int = 0, sleep=None) -> int:
    """Stream a path through the protocol, as a device would: ``points (T, 3)`` in the robot
    base frame (m) sent as ``position`` datagrams in device coordinates (``mapping``'s inverse),
    ``rate_hz`` per second. With ``record``: the first point, ``settle_s`` to let the robot get
    there, ``record``, the path, ``stop``. ``garbage_every = k`` also sends a malformed datagram
    after every k-th point (robustness tests). Returns the number of datagrams sent."""
    import time

    mapping = mapping or Mapping()
    sleep = sleep or time.sleep
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = [b"", b"not json", b"[1, 2, 3]", b'{"type": "position", "p": [1, 2]}', b'{"type": "warp"}',
            b'{"type": "position", "p": [NaN, 0, 0]}', bytes([0xff, 0xfe]), b'{"type": "button", "name": "boom"}']
    sent = 0

    def send(data: bytes) -> None:
        nonlocal sent
        sock.sendto(data, (host, port))
        sent += 1

    try:
        pts = [tuple(float(v) for v in p) for p in points]
        if record:
            send(encode("position", mapping.inverse(pts[0])))
            sleep(settle_s)
            send(encode("button", "record"))
        for i, p in enumerate(pts):
            send(encode("position", mapping.inverse(p)))
            if garbage_every and (i + 1) % garbage_every == 0:
                send(junk[(i // garbage_every) % len(junk)])
            sleep(1.0 / rate_hz)
        if record:
            sleep(settle_s / 2)
            send(encode("button", "stop"))
    finally:
        sock.close()
    return sent
