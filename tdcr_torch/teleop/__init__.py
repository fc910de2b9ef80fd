"""Teleoperation: record demonstrations in the browser (viser) or from a device over UDP.

:mod:`.protocol` (the datagrams, the device mapping, the receiver), :mod:`.session` (the
recording session: handle, IK following, saving), :mod:`.app` (the viser web app, ``tdcr teleop``).
"""

from .protocol import BUTTONS, Mapping, Message, UDPReceiver, encode, parse_datagram
from .session import SessionState, TeleopSession

__all__ = ["BUTTONS", "Mapping", "Message", "UDPReceiver", "encode", "parse_datagram", "SessionState",
           "TeleopSession", "run_teleop", "TeleopApp"]


def __getattr__(name):  # the app imports viser: only when asked for
    if name in ("run_teleop", "TeleopApp"):
        from . import app

        return getattr(app, name)
    raise AttributeError(name)
