"""Teleoperation recorder (tdcr teleop): the device protocol, the recording session, UDP end to end
(a streamed path is recorded and followed; garbage does not stop it), robustness (a taken port,
a killed server), training on the recordings, and the web app in a real headless browser
(Chromium driven by Playwright): the page shows the robot, a drag of the handle moves the tip,
record -> stop writes a valid demonstration; the screenshot goes to $TDCR_TELEOP_SCREENSHOT
(reports/teleop.png for the README) or the test's temporary folder."""

import json
import math
import re
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from tdcr_torch.demos import load_dataset
from tdcr_torch.tasks import load_task
from tdcr_torch.teleop.protocol import Mapping, encode, parse_datagram, play
from tdcr_torch.teleop.session import TeleopSession

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port(kind=socket.SOCK_STREAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _serve(task: str, out, n: int):
    """The web app on a free port in a thread of this process (its session, app, thread and the
    events it emitted)."""
    from tdcr_torch.teleop.app import TeleopApp

    events = []
    session = TeleopSession(load_task(task), out, n=n)
    app = TeleopApp(session, port=_free_port(), udp_port=0, rate_hz=30, emit=events.append)
    th = threading.Thread(target=app.run, kwargs={"max_seconds": 120}, daemon=True)
    th.start()
    return session, app, th, events


def _launch(p):
    """Debian's Chromium, headless, software WebGL, no background network (this machine has none)."""
    return p.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
        "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"])


def button(page, name):
    """The page's visible button ``name`` (viser renders its panel twice: desktop and mobile)."""
    return page.locator("button:visible", has_text=re.compile(f"^{re.escape(name)}$")).first


def _dist_to_curve(p: torch.Tensor, curve: torch.Tensor) -> torch.Tensor:
    """Distance of each point ``(T, 3)`` to a dense polyline ``(n, 3)`` (to its vertices)."""
    return torch.cdist(p, curve).min(1).values


def test_protocol_parses_valid_and_rejects_malformed():
    assert parse_datagram(encode("position", (0.1, -0.02, 0.13))).value == (0.1, -0.02, 0.13)
    assert parse_datagram(b'{"type": "delta", "d": [0, 0.001, 0]}').value == (0.0, 0.001, 0.0)
    assert parse_datagram(encode("button", "record")).value == "record"
    for bad in (b"", b"\xff\xfe", b"not json", b"[1,2,3]", b'{"type": "position", "p": [1, 2]}',
                b'{"type": "position", "p": [1, 2, "x"]}', b'{"type": "position", "p": [NaN, 0, 0]}',
                b'{"type": "position", "p": [1e400, 0, 0]}', b'{"type": "position", "p": [true, 0, 0]}',
                b'{"type": "button", "name": "boom"}', b'{"type": "warp"}', b'{"p": [0, 0, 0]}',
                b"[" * 100000):
        assert parse_datagram(bad) is None, bad
    m = Mapping(0.5, (0.1, 0.0, 0.05))
    assert m.position((0.2, 0.4, 0.0)) == pytest.approx((0.2, 0.2, 0.05))
    assert m.position(m.inverse((0.11, -0.03, 0.12))) == pytest.approx((0.11, -0.03, 0.12))
    with pytest.raises(ValueError, match="--map-scale"):
        Mapping(0.0)


def test_session_records_valid_teleoperated_demonstrations(tmp_path):
    """The handle moved along the ideal curve, record -> stop: a demonstration that loads and
    validates, source teleoperated, tip = FK(q), the commanded handle as target, within 2 mm of
    the curve; discard keeps nothing; n reached -> done."""
    events = []
    s = TeleopSession(load_task("eight"), tmp_path / "d", n=2, on_event=events.append)

    def draw():  # the handle along the current context's ideal curve, recording at 20 Hz
        s.record(now=0.0)
        for i, p in enumerate(s.ideal_curve(80)):
            s.set_handle(p)
            s.tick(now=0.05 * (i + 1))

    draw()
    s.discard()
    assert len(list((tmp_path / "d" / "demos").glob("*.npz"))) == 0
    for _ in range(2):
        draw()
        s.stop()
    assert s.done and [e["event"] for e in events].count("saved") == 2 and events[-1]["event"] == "done"
    ds = load_dataset(tmp_path / "d")
    assert len(ds) == 2
    robot = s.robot
    for d in ds:
        assert d.meta["source"] == "teleoperated" and d.meta["task"] == "eight"
        assert float((robot.fk(d.q).tip - d.tip).abs().max()) < 1e-12
        ideal = load_task("eight").ideal_curve(d.context, 2000)
        assert float(_dist_to_curve(d.tip, ideal).max()) < 2e-3
        assert float((d.tip - d.target).norm(dim=-1).max()) < 1e-4  # the robot followed the handle


def _start_headless(tmp_path, *extra, n=3, rate=60):
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tdcr_torch.cli", "teleop", "--task", "eight", "--out",
                             str(tmp_path / "rec"), "--n", str(n), "--headless", "--port", str(port), "--udp-port", "0",
                             "--rate", str(rate), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    return proc


def _read_event(proc, timeout=60.0):
    line = proc.stdout.readline()
    if not line:
        raise AssertionError(f"teleop exited: {proc.stderr.read()[-2000:]}")
    return json.loads(line)


def test_udp_stream_is_recorded_and_followed_despite_garbage(tmp_path):
    """`tdcr teleop --headless`: paths streamed over UDP through the device mapping (0.5 scale and
    an offset, as the authors' haptic setup), malformed datagrams interleaved, are each saved as a
    demonstration whose tip follows the path within 2 mm; the process exits 0 after --n; the
    recordings train a model through `tdcr fit`."""
    mapping = Mapping(0.5, (0.02, -0.01, 0.03))
    proc = _start_headless(tmp_path, "--map-scale", "0.5", "--map-offset", "0.02,-0.01,0.03", n=3)
    try:
        ready = _read_event(proc)
        assert ready["event"] == "ready" and ready["url"].startswith("http://127.0.0.1:")
        host, port = ready["udp"]
        task = load_task("eight")
        for _ in range(3):
            ctx = _read_event(proc)
            assert ctx["event"] == "context"
            curve = task.ideal_curve(torch.tensor(ctx["kappa"], dtype=torch.float64), 90)
            play(curve.tolist(), host, port, rate_hz=60, mapping=mapping, settle_s=0.4, garbage_every=3)
            while (e := _read_event(proc))["event"] != "saved":
                assert e["event"] in ("record", "discarded") and e["event"] != "discarded", e
            assert Path(e["path"]).exists() and e["malformed"] > 0  # the garbage was counted, not fatal
        assert _read_event(proc)["event"] == "done"
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    ds = load_dataset(tmp_path / "rec")
    assert len(ds) == 3
    for d in ds:
        assert d.meta["source"] == "teleoperated"
        ideal = task.ideal_curve(d.context, 2000)
        err = _dist_to_curve(d.tip, ideal)
        assert float(err.max()) < 2e-3, float(err.max())
        assert len(d.t) >= 60
    # the recordings train through the normal path
    from tdcr_torch.cli import main

    assert main(["fit", "--config", "eight/ridge", "--data.data_dir", str(tmp_path / "rec"),
                 "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"), "--trainer.max_epochs", "1",
                 "--trainer.enable_progress_bar", "false"]) == 0
    assert list((tmp_path / "runs").rglob("last.ckpt"))


def test_taken_port_is_one_line_exit_2(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    try:
        r = subprocess.run([sys.executable, "-m", "tdcr_torch.cli", "teleop", "--task", "eight", "--out",
                            str(tmp_path / "x"), "--headless", "--port", str(port)], capture_output=True, text=True,
                           cwd=ROOT, timeout=120)
    finally:
        busy.close()
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--port" in lines[0], r.stderr
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    u.bind(("127.0.0.1", 0))
    try:
        r = subprocess.run([sys.executable, "-m", "tdcr_torch.cli", "teleop", "--task", "eight", "--out",
                            str(tmp_path / "y"), "--headless", "--port", str(_free_port()), "--udp-port",
                            str(u.getsockname()[1])], capture_output=True, text=True, cwd=ROOT, timeout=120)
    finally:
        u.close()
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--udp-port" in r.stderr


def test_killed_server_loses_no_saved_demonstration(tmp_path):
    proc = _start_headless(tmp_path, n=5)
    try:
        ready = _read_event(proc)
        host, port = ready["udp"]
        task = load_task("eight")
        ctx = _read_event(proc)
        curve = task.ideal_curve(torch.tensor(ctx["kappa"], dtype=torch.float64), 40)
        play(curve.tolist(), host, port, rate_hz=60, settle_s=0.3)
        while _read_event(proc)["event"] != "saved":
            pass
        _read_event(proc)  # the next context
        play(curve.tolist()[:20], host, port, rate_hz=60, settle_s=0.2, record=False)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.sendto(encode("button", "record"), (host, port))
        time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)  # mid-recording
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    ds = load_dataset(tmp_path / "rec")  # validates every file
    assert len(ds) == 1 and ds[0].meta["source"] == "teleoperated"


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium (CI installs Debian's chromium)")
def test_browser_drag_moves_the_tip_and_record_stop_saves(tmp_path):
    """In headless Chromium: the page loads and shows the robot; dragging the handle's x arrow
    (projected with the client's own camera) moves the robot's tip on the server; Record -> Stop
    (the page's buttons) writes a demonstration that passes dataset validation."""
    pw = pytest.importorskip("playwright.sync_api")
    import numpy as np

    from tdcr_torch.teleop.app import GIZMO_SCALE

    session, app, th, events = _serve("eight", tmp_path / "web", 1)
    W, H = 1000, 700

    def project(cam, p):
        pos, look, up = (np.asarray(v, dtype=float) for v in (cam.position, cam.look_at, cam.up_direction))
        f = (look - pos) / np.linalg.norm(look - pos)
        r = np.cross(f, up)
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        d = np.asarray(p, dtype=float) - pos
        z, t = d @ f, math.tan(cam.fov / 2)
        return ((d @ r) / (z * t * cam.aspect) + 1) / 2 * W, (1 - (d @ u) / (z * t)) / 2 * H

    with pw.sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": W, "height": H})
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=60000)
            button(page, "Record").wait_for(timeout=60000)
            deadline = time.time() + 30
            while app.clients < 1 and time.time() < deadline:
                time.sleep(0.1)
            assert app.clients == 1
            time.sleep(2.0)  # the scene and the camera reach the client
            shot = page.screenshot()
            from PIL import Image
            import io

            img = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"), dtype=float)
            blue = ((img[..., 2] > 150) & (img[..., 0] < 90)).sum()  # the backbone's blue tube is drawn
            assert blue > 500, blue
            cam = next(iter(app.server.get_clients().values())).camera
            h0, tip0 = session.handle.clone(), session.tip.clone()
            a = project(cam, h0.numpy() + np.array([0.8 * GIZMO_SCALE, 0, 0]))
            b = project(cam, h0.numpy() + np.array([1.3 * GIZMO_SCALE, 0, 0]))
            button(page, "Record").click()
            page.mouse.move(*a)
            page.mouse.down()
            for k in range(1, 16):
                page.mouse.move(a[0] + (b[0] - a[0]) * k / 15, a[1] + (b[1] - a[1]) * k / 15)
                time.sleep(0.05)
            page.mouse.up()
            time.sleep(1.0)
            moved = float((session.tip - tip0).norm())
            assert moved > 5e-3, (moved, session.handle, h0)  # confirmed on the server side
            assert float(session.handle[0] - h0[0]) > 5e-3  # along +x, as dragged
            # the README's screenshot: TDCR_TELEOP_SCREENSHOT=reports/teleop.png (a test run leaves the tree as it is)
            out = Path(os.environ.get("TDCR_TELEOP_SCREENSHOT") or tmp_path / "teleop.png")
            page.screenshot(path=str(out))
            assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            button(page, "Stop").click()
            deadline = time.time() + 30
            while not any(e["event"] == "saved" for e in events) and time.time() < deadline:
                time.sleep(0.1)
        finally:
            browser.close()
    th.join(timeout=30)
    saved = [e for e in events if e["event"] == "saved"]
    assert len(saved) == 1
    ds = load_dataset(tmp_path / "web")
    assert len(ds) == 1 and ds[0].meta["source"] == "teleoperated" and len(ds[0].t) >= 10
    assert float((ds[0].tip[-1] - ds[0].tip[0]).norm()) > 5e-3  # the drag is in the recording


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium (CI installs Debian's chromium)")
def test_second_browser_and_a_disconnect_lose_nothing(tmp_path):
    """Two browsers on one recorder: the first records, closes mid-recording (a disconnect); the
    second stops, and the demonstration is saved; a third connects afterwards and sees the next
    context."""
    pw = pytest.importorskip("playwright.sync_api")
    session, app, th, events = _serve("double_sphere", tmp_path / "two", 2)

    with pw.sync_playwright() as p:
        browser = _launch(p)
        try:
            pages = [browser.new_page(viewport={"width": 900, "height": 650}) for _ in range(2)]
            for pg in pages:
                pg.goto(app.url)
                button(pg, "Record").wait_for(timeout=60000)
            deadline = time.time() + 30
            while app.clients < 2 and time.time() < deadline:
                time.sleep(0.1)
            assert app.clients == 2
            button(pages[0], "Record").click()
            for _ in range(5):
                button(pages[0], "+z").click()
                time.sleep(0.15)
            pages[0].close()  # a browser goes away mid-recording
            deadline = time.time() + 30
            while app.clients > 1 and time.time() < deadline:
                time.sleep(0.1)
            assert app.clients == 1 and session.state.recording
            button(pages[1], "Stop").click()
            deadline = time.time() + 30
            while not any(e["event"] == "saved" for e in events) and time.time() < deadline:
                time.sleep(0.1)
            third = browser.new_page()
            third.goto(app.url)
            button(third, "Record").wait_for(timeout=60000)
        finally:
            browser.close()
    app.session.n = app.session.state.saved  # end the loop
    th.join(timeout=30)
    ds = load_dataset(tmp_path / "two")
    assert len(ds) == 1 and ds[0].meta["source"] == "teleoperated" and len(ds[0].t) >= 5
    assert float(ds[0].tip[-1, 2] - ds[0].tip[0, 2]) > 4e-3  # the five 2 mm nudges along +z
    assert session.state.context_index == 2


def test_session_keeps_the_body_out_and_reports_it(tmp_path):
    """On the double sphere the session uses the scripted demonstrator's clearance term (the task
    config's barrier): tracing the ideal curve of a context whose body goes 0.95 mm into a sphere
    without it, the body stays out with it while the tip follows the handle; the reported
    penetration is the body's (body_penetration), and the red nodes are the ones deeper than the
    limit."""
    from tdcr_torch.tasks.clearance import PENETRATION_LIMIT, body_penetration

    worst = {}
    for clear in (False, True):
        s = TeleopSession(load_task("double_sphere"), tmp_path / f"d{clear}", n=1, seed=2)
        assert s.clearance is not None and s.clearance.barrier == 1e-3
        if not clear:
            s.clearance = None
        w = 0.0
        for i, p in enumerate(s.ideal_curve(100)):
            s.set_handle(p)
            s.tick(now=0.05 * i)
            s.update_body()
            pen = body_penetration(s.robot, s.q, s.environment)
            assert abs(float(pen.centerline) - s.state.penetration_m) < 1e-12
            assert s.state.tracking_error_m < 1e-4
            red = s.penetrating_nodes()
            want = pen.checked & (pen.depth > PENETRATION_LIMIT)
            assert red.shape[0] == int(want.sum())
            w = max(w, s.state.penetration_m)
        worst[clear] = w
    assert worst[False] > PENETRATION_LIMIT and worst[True] <= PENETRATION_LIMIT, worst
