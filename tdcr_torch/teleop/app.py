"""``tdcr teleop``: record demonstrations in the browser (viser) or from a device over UDP.

The web app (viser ships its browser client; nothing is fetched at run time) shows the robot's
backbone as a tube, updated live by IK; the environment of the current context (the plane with
the start mark and the box the ideal eight spans; the two spheres; the anatomy mesh); ``p_ref``;
the ideal curve, faintly (toggle); the trace recorded so far; and, in red, the backbone nodes that
are in the tissue (:meth:`~tdcr_torch.teleop.session.TeleopSession.penetrating_nodes`). The handle
is a draggable gizmo (the virtual haptic device); buttons record, stop, discard and skip to the
next context, nudge the handle by 2 mm along each axis; the panel shows k of n, the live IK rate,
the tracking error, the body's penetration and the count of malformed datagrams.

Machine-readable events go to stdout, one JSON object per line (everything else goes to stderr):
``{"event": "ready", "url": ..., "udp": [host, port]}`` once serving, ``context`` for each new
context (its fields, the start point), ``record``, ``saved`` (``path``, ``index``),
``discarded``, ``done``. The process exits 0 after ``--n`` demonstrations.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from ..tasks.base import Task
from .protocol import Mapping, UDPReceiver, check_port_free
from .session import TeleopSession

__all__ = ["TeleopApp", "run_teleop"]

NUDGE_M = 0.002
GIZMO_SCALE = 0.04  # m: the handle's arrows


def _np(t) -> np.ndarray:
    return np.asarray(torch.as_tensor(t).detach().double().cpu().numpy(), dtype=np.float64)


class TeleopApp:
    """A :class:`TeleopSession` served by viser, fed by UDP, ticking at ``rate_hz``.

    Args:
        session: the recording session.
        host, port: where the web app listens (default 127.0.0.1: this machine only).
        udp_port: the device port (``0``: any free one).
        rate_hz: ticks per second (IK solve, scene update, one sample when recording).
        emit: where the JSON events go (default: stdout, one per line).
    """

    def __init__(self, session: TeleopSession, host: str = "127.0.0.1", port: int = 8080, udp_port: int = 9870,
                 rate_hz: float = 30.0, emit=None):
        import viser

        self.session = session
        self.rate_hz = float(rate_hz)
        self._stdout = sys.stdout
        self._emit_fn = emit or self._print
        self._lock = threading.RLock()
        self._dirty_env = True
        check_port_free(host, port, socket.SOCK_STREAM, "--port")
        self.udp = UDPReceiver(host, udp_port)
        session.on_event = self._on_session_event
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner is not an event
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        self._clients = 0
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda c: self._count(-1))
        self._build_gui()
        self._build_scene()

    # ------------------------------------------------------------------ events
    def _print(self, event: dict) -> None:
        self._stdout.write(json.dumps(event) + "\n")
        self._stdout.flush()

    def _on_session_event(self, event: dict) -> None:
        if event["event"] == "context":
            self._dirty_env = True
        if event["event"] in ("saved", "done"):  # the log: what arrived, what was ignored
            event = {**event, "datagrams": self.udp.received, "malformed": self.udp.malformed}
            print(f"teleop: {event['event']}: {self.session.state.saved} of {self.session.n}; UDP "
                  f"{self.udp.received} datagrams, {self.udp.malformed} malformed (ignored)", file=sys.stderr)
        self._emit_fn(event)

    def _on_connect(self, client) -> None:
        self._count(+1)
        client.camera.position = tuple(self._camera[0])
        client.camera.look_at = tuple(self._camera[1])

    def _count(self, d: int) -> None:
        with self._lock:
            self._clients += d

    @property
    def clients(self) -> int:
        return self._clients

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        g = self.server.gui
        self.status = g.add_markdown("")
        with g.add_folder("Record"):
            for name in ("record", "stop", "discard", "next"):
                b = g.add_button(name.capitalize())
                b.on_click(lambda _e, n=name: self._locked(self.session.button, n))
        with g.add_folder("Nudge (2 mm)"):
            for k, axis in enumerate("xyz"):
                for sign in (+1, -1):
                    b = g.add_button(f"{'+' if sign > 0 else '−'}{axis}")
                    d = [0.0, 0.0, 0.0]
                    d[k] = sign * NUDGE_M
                    b.on_click(lambda _e, d=tuple(d): self._locked(self._nudge, d))
        self.show_ideal = g.add_checkbox("Show ideal curve", initial_value=True)
        self.show_ideal.on_update(lambda _e: self._set_ideal_visible())

    def _locked(self, fn, *a):
        with self._lock:
            fn(*a)

    def _nudge(self, d) -> None:
        self.session.nudge(d)
        self._move_gizmo()

    def _set_ideal_visible(self) -> None:
        if getattr(self, "_ideal", None) is not None:
            self._ideal.visible = bool(self.show_ideal.value)

    # ------------------------------------------------------------------ scene
    def _build_scene(self) -> None:
        sc = self.server.scene
        r = float(self.session.robot.spec.backbone.outer_radius)
        self._tube_thickness = max(2 * r, 0.003)
        pos = _np(self.session.robot.fk(self.session.q).positions)
        self.tube = sc.add_spline_catmull_rom("/robot/backbone", points=pos, thickness=self._tube_thickness,
                                              color=(40, 90, 200))
        sc.add_frame("/robot/base", axes_length=0.02, axes_radius=0.001)
        self.gizmo = sc.add_transform_controls("/handle", scale=GIZMO_SCALE, disable_rotations=True, depth_test=False,
                                               position=tuple(_np(self.session.handle)))

        @self.gizmo.on_update
        def _(_event) -> None:
            with self._lock:
                self.session.set_handle(np.asarray(self.gizmo.position, dtype=np.float64))

        self.trace = None
        self.red = None  # the penetrating nodes
        self._body_t = -1.0
        self._ideal = None
        self._env_nodes: list = []
        self._refresh_env()

    def _refresh_env(self) -> None:
        from ..tasks.geometry import Plane, SphereUnion, TriangleMesh

        sc = self.server.scene
        for h in self._env_nodes:
            h.remove()
        self._env_nodes = []
        s, task, kappa = self.session, self.session.task, self.session.kappa
        env = task.environment(kappa)
        start = _np(task.start(kappa))
        if task.has_ideal_curve:
            ideal = _np(s.ideal_curve(200))
        else:  # a scene of recorded demonstrations: the region about the start stands in for the curve
            ideal = start + 0.02 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        gray = (150, 150, 160)
        if isinstance(env, Plane):
            c = env.to_plane(torch.as_tensor(ideal))
            lo, hi = c.min(0).values, c.max(0).values
            pad = 0.3 * (hi - lo).max()
            corners = [(lo[0] - pad, lo[2] - pad), (hi[0] + pad, lo[2] - pad), (hi[0] + pad, hi[2] + pad),
                       (lo[0] - pad, hi[2] + pad)]
            V = _np(env.from_plane(torch.tensor([[a, 0.0, b] for a, b in corners], dtype=torch.float64)))
            self._env_nodes.append(sc.add_mesh_simple("/env/plane", vertices=V.astype(np.float32),
                                                      faces=np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32),
                                                      color=gray, opacity=0.35, side="double"))
            box = [(lo[0], lo[2]), (hi[0], lo[2]), (hi[0], hi[2]), (lo[0], hi[2])]
            B = _np(env.from_plane(torch.tensor([[a, 0.0, b] for a, b in box], dtype=torch.float64)))
            segs = np.stack([np.stack((B[i], B[(i + 1) % 4])) for i in range(4)])
            self._env_nodes.append(sc.add_line_segments("/env/box", points=segs.astype(np.float32),
                                                        colors=(90, 90, 90), thickness=1.5,
                                                        thickness_units="screen"))
        elif isinstance(env, SphereUnion):
            for i, sp in enumerate(env.spheres):
                self._env_nodes.append(sc.add_icosphere(f"/env/sphere{i}", radius=float(sp.radius),
                                                        position=tuple(_np(sp.center)), color=gray, opacity=0.5))
        elif isinstance(env, TriangleMesh):
            self._env_nodes.append(sc.add_mesh_simple("/env/mesh", vertices=_np(env.vertices).astype(np.float32),
                                                      faces=_np(env.faces).astype(np.uint32), color=gray,
                                                      opacity=0.4, side="double"))
        self._env_nodes.append(sc.add_icosphere("/env/p_ref", radius=0.002, position=tuple(start),
                                                color=(220, 60, 60)))
        self._ideal = sc.add_spline_catmull_rom("/env/ideal", points=ideal, thickness=0.001, color=(60, 170, 90),
                                                visible=bool(self.show_ideal.value) and task.has_ideal_curve)
        self._env_nodes.append(self._ideal)
        # the task in front, the robot (base at the origin, along +z) beside it: from the plane's
        # robot side (or from -y), a little above
        look = 0.7 * ideal.mean(0) + 0.3 * np.array([0.0, 0.0, 0.5 * s.robot.length])
        n = _np(env.normal) if isinstance(env, Plane) else np.array([0.0, -1.0, 0.0])
        d = n / np.linalg.norm(n) + np.array([0.0, -0.6, 0.35])
        self._camera = (look + 1.5 * s.robot.length * d / np.linalg.norm(d), look)
        for c in self.server.get_clients().values():
            c.camera.position, c.camera.look_at = tuple(self._camera[0]), tuple(self._camera[1])
        self._move_gizmo()
        self._dirty_env = False

    def _move_gizmo(self) -> None:
        self.gizmo.position = tuple(_np(self.session.handle))

    def _update_scene(self) -> None:
        s = self.session
        if self._dirty_env:
            self._refresh_env()
        self.tube.points = _np(s.robot.fk(s.q).positions)
        now = time.perf_counter()
        if self._clients > 0 and now - self._body_t >= 0.1:  # the body against the tissue, at 10 Hz
            self._body_t = now
            s.update_body()
            if self.red is not None:
                self.red.remove()
                self.red = None
            bad = s.penetrating_nodes()
            if len(bad):  # the body in the tissue, in red
                self.red = self.server.scene.add_point_cloud("/robot/penetrating", points=_np(bad).astype(np.float32),
                                                             colors=(220, 30, 30), point_size=self._tube_thickness * 1.3)
        pts = [p[2] for p in s._trace]
        if self.trace is not None:
            self.trace.remove()
            self.trace = None
        if len(pts) >= 2:
            self.trace = self.server.scene.add_point_cloud("/trace", points=_np(torch.stack(pts)).astype(np.float32),
                                                           colors=(230, 120, 20), point_size=0.0015)
        st = s.state
        rec = "**recording**" if st.recording else "idle"
        self.status.content = (f"**{s.task.name}** — {st.saved} of {st.n} saved, context {st.context_index} — {rec} "
                               f"({st.samples} samples)  \nIK {st.ik_rate_hz:.0f} Hz, tracking "
                               f"{1e3 * st.tracking_error_m:.2f} mm, body in tissue "
                               f"{1e3 * st.penetration_m:.1f} mm  \nUDP {self.udp.host}:{self.udp.port}, "
                               f"{self.udp.received} datagrams, {self.udp.malformed} malformed")

    # ------------------------------------------------------------------ loop
    def run(self, max_seconds: float | None = None) -> int:
        """Serve until ``n`` demonstrations are saved (returns 0) or ``max_seconds`` pass (1)."""
        self._emit_fn({"event": "ready", "url": self.url, "udp": [self.udp.host, self.udp.port]})
        self._emit_fn(self.session.context_event())
        period = 1.0 / self.rate_hz
        t_end = None if max_seconds is None else time.perf_counter() + max_seconds
        try:
            while not self.session.done:
                t = time.perf_counter()
                with self._lock:
                    moved = False
                    for msg in self.udp.drain():
                        self.session.apply(msg)
                        moved = moved or msg.type in ("position", "delta")
                        if self.session.done:
                            break
                    self.session.state.malformed = self.udp.malformed
                    if self.session.done:
                        break
                    self.session.tick()
                    if moved:
                        self._move_gizmo()
                    self._update_scene()
                if t_end is not None and time.perf_counter() > t_end:
                    return 1
                time.sleep(max(0.0, period - (time.perf_counter() - t)))
            return 0
        finally:
            self.close()

    def close(self) -> None:
        self.udp.close()
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()


def run_teleop(task: Task, out: str | Path, n: int = 20, *, robot=None, host: str = "127.0.0.1", port: int = 8080,
               udp_port: int = 9870, headless: bool = False, mapping: Mapping | None = None, seed: int = 0,
               rate_hz: float = 30.0, split: str = "train") -> int:
    """What ``tdcr teleop`` runs; returns the exit status."""
    session = TeleopSession(task, out, n, robot=robot, mapping=mapping or Mapping(), seed=seed, split=split)
    app = TeleopApp(session, host=host, port=port, udp_port=udp_port, rate_hz=rate_hz)
    if not headless:
        import webbrowser

        threading.Timer(0.5, lambda: webbrowser.open(app.url)).start()
    return app.run()
