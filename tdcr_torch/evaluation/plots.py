"""Figures (PNG, headless: matplotlib's Agg backend) of tasks, demonstrations, plans and experiments."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

__all__ = ["plot_demos", "plot_personas", "plot_execution", "save_figure", "curves_figure", "plot_plans",
           "plot_scores_against_d", "plot_score_bars"]


def _plt():
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save as PNG atomically and close the figure."""
    import io

    from ..utils.io import write_bytes_atomic

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        _plt().close(fig)
    write_bytes_atomic(path, buf.getvalue())
    return Path(path)


def _draw_env(ax, task, kappa, span):
    from ..tasks.geometry import Plane, SphereUnion, TriangleMesh

    env = task.environment(kappa)
    if isinstance(env, Plane):
        a = np.linspace(-span[0], span[0], 2)
        b = np.linspace(-span[1], span[1], 2)
        A, B = np.meshgrid(a, b)
        c = torch.stack((torch.tensor(A), torch.zeros(2, 2, dtype=torch.float64), torch.tensor(B)), -1)
        P = env.from_plane(c + env.to_plane(task.start(kappa))[None, None] * torch.tensor([1.0, 0.0, 1.0])).numpy()
        ax.plot_surface(P[..., 0], P[..., 1], P[..., 2], color="tab:gray", alpha=0.15, linewidth=0)
    elif isinstance(env, SphereUnion):
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
        for s in env.spheres:
            c = s.center.numpy()
            ax.plot_wireframe(c[0] + s.radius * np.cos(u) * np.sin(v), c[1] + s.radius * np.sin(u) * np.sin(v),
                              c[2] + s.radius * np.cos(v), color="tab:gray", alpha=0.25, linewidth=0.5)
    elif isinstance(env, TriangleMesh):
        V, F = env.vertices.numpy(), env.faces.numpy()
        ax.plot_trisurf(V[:, 0], V[:, 1], V[:, 2], triangles=F, color="tab:gray", alpha=0.12, linewidth=0)


def _equal(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2 * 1.1 + 1e-3
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def plot_demos(task, demos, robot=None, path: str | Path = "demos.png", max_panels: int = 3, title: str = ""):
    """Overview of all demonstrations plus panels of single demonstrations with their
    environment, ideal curve and the robot's shape at the start. Returns the PNG path."""
    plt = _plt()
    n_pan = min(max_panels, len(demos))
    fig = plt.figure(figsize=(5 * (1 + n_pan), 5))
    ax = fig.add_subplot(1, 1 + n_pan, 1, projection="3d")
    allp = []
    for d in demos:
        p = d.tip.numpy()
        allp.append(p)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.8, color="tab:blue" if d.split == "train" else "tab:orange")
    if demos:
        _draw_env(ax, task, demos[0].context, (0.06, 0.04))
    P = np.concatenate(allp) if allp else np.zeros((1, 3))
    ax.scatter([0], [0], [0], color="k", s=10)
    _equal(ax, np.concatenate((P, np.zeros((1, 3)))))
    ax.set_title(f"{title or task.name}: {len(demos)} demonstrations\n(blue train, orange test; robot base at o)")
    for i in range(n_pan):
        d = demos[i]
        a = fig.add_subplot(1, 1 + n_pan, 2 + i, projection="3d")
        _draw_env(a, task, d.context, (0.06, 0.04))
        p = d.tip.numpy()
        pts = [p]
        if task.has_ideal_curve:
            ideal = task.ideal_curve(d.context, 300).numpy()
            a.plot(ideal[:, 0], ideal[:, 1], ideal[:, 2], "k--", lw=1, label="ideal")
            pts.append(ideal)
        a.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:blue", lw=1.2, label="demonstration")
        if robot is not None:
            with torch.no_grad():
                bb = robot.fk(d.q[:1].to(robot.dtype)).positions[0].double().numpy()
            a.plot(bb[:, 0], bb[:, 1], bb[:, 2], color="tab:red", lw=2, label="robot at start")
            pts.append(bb)
        names = ", ".join(f"{k}={np.round(v, 3).tolist()}" for k, v in d.meta.get("context", {}).items() if k != "bias")
        a.set_title(f"demo {d.meta.get('index')}: {names}", fontsize=8)
        _equal(a, np.concatenate(pts))
        _, nrm = task.environment(d.context).closest_point(d.tip[:1])
        nx, ny, nz = nrm[0].tolist()  # look at the surface from the robot's side
        a.view_init(elev=float(np.degrees(np.arcsin(np.clip(nz, -1, 1)))) * 0.6 + 10,
                    azim=float(np.degrees(np.arctan2(ny, nx))) + 25)
        a.legend(fontsize=7, loc="upper left")
    return save_figure(fig, path)


def plot_personas(task, demos, path: str | Path = "personas.png", title: str = "") -> Path:
    """The demonstrators side by side: per persona (``meta["persona"]``), every demonstration
    in the task's tangent frame at its start (the eight mapped to its reference frame first), the
    ideal curves dashed; and a last panel of speed against curvature (log-log, the two-thirds
    power law's slope -1/3 for reference). Returns the PNG path."""
    from ..demos.analysis import speed_and_curvature

    plt = _plt()
    groups: dict[str, list] = {}
    for d in demos:
        groups.setdefault(d.meta.get("persona", "unknown"), []).append(d)
    names = sorted(groups)
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(4.2 * (len(names) + 1), 4.2))
    axes = np.atleast_1d(axes)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, name, col in zip(axes, names, colors):
        for d in groups[name]:
            p0, e1, e2, _ = task.tangent_frame(d.context)
            curves = ([(task.ideal_curve(d.context, 300), dict(color="k", lw=0.6, ls="--", alpha=0.5))]
                      if task.has_ideal_curve else []) + [(d.tip, dict(color=col, lw=0.8))]
            for curve, style in curves:
                x = task.to_reference(d.context, curve[None].double())[0] - p0
                ax.plot((x @ e1).numpy() * 1e3, (x @ e2).numpy() * 1e3, **style)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{name}: {len(groups[name])} demonstrations", fontsize=9)
        ax.set_xlabel("e1 (mm)")
        ax.set_ylabel("e2 (mm)")
    ax = axes[-1]
    every_v, every_k = [], []
    for name, col in zip(names, colors):
        lv, lk = [], []
        for d in groups[name]:
            if len(d.t) < 8:
                continue
            sp, k = speed_and_curvature(d.t, d.tip)
            ok = (sp > 0.2 * np.median(sp)) & (k > 0)
            lv.append(np.log10(sp[ok]))
            lk.append(np.log10(k[ok]))
        if lv:
            ax.scatter(np.concatenate(lk), np.concatenate(lv), s=1, alpha=0.3, color=col, label=name)
            every_v += lv
            every_k += lk
    if every_v:
        kc, vc = np.median(np.concatenate(every_k)), np.median(np.concatenate(every_v))
        xs = np.array(ax.get_xlim())
        ax.plot(xs, vc - (xs - kc) / 3, "k--", lw=1, label="slope -1/3")
        ax.legend(fontsize=7, markerscale=6)
    ax.set_xlabel("log10 curvature (1/m)")
    ax.set_ylabel("log10 speed (m/s)")
    ax.set_title("speed against curvature", fontsize=9)
    fig.suptitle(title or f"{task.name}: demonstrators side by side")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_execution(panels, path: str | Path, title: str = "") -> Path:
    """The paper's Figs. 2, 4 and 6: per panel the environment, the held-out demonstration, the
    executed curve (configurations interpolated between waypoints), the executed waypoints and
    robot backbones along it. ``panels``: dicts with ``task``, ``robot``, ``context (k,)``,
    ``demo (T, 3)``, ``q (M, n_q)``, ``dense (P, 3)`` and a ``label``; optionally ``motion``
    (a :class:`~tdcr_torch.planning.motion.Motion` of one trajectory, the planner's continuous
    motion): its tip path, and its backbones at four steps and at its deepest one, the nodes
    deeper than :data:`~tdcr_torch.tasks.clearance.PENETRATION_LIMIT` in the tissue (within the
    checked margins) marked in red. Returns the PNG path."""
    from ..tasks.clearance import PENETRATION_LIMIT, BodyMargins

    plt = _plt()
    fig = plt.figure(figsize=(5.5 * len(panels), 5.2))
    for i, pn in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        task, robot, k = pn["task"], pn["robot"], pn["context"]
        _draw_env(ax, task, k, (0.06, 0.04))
        demo, dense = np.asarray(pn["demo"]), np.asarray(pn["dense"])
        ax.plot(demo[:, 0], demo[:, 1], demo[:, 2], color="tab:blue", lw=1, label="demonstration (held out)")
        ax.plot(dense[:, 0], dense[:, 1], dense[:, 2], color="tab:green", lw=1.6,
                label="executed (waypoint IK, joints interpolated)")
        q = pn["q"]
        with torch.no_grad():
            fk = robot.fk(torch.as_tensor(q).to(robot.dtype), check_bounds=False)
        tips = fk.tip.double().numpy()
        ax.scatter(tips[:, 0], tips[:, 1], tips[:, 2], color="tab:green", s=12)
        pts = [demo, dense, np.zeros((1, 3))]
        mo = pn.get("motion")
        label = pn.get("label", task.name)
        if mo is None:
            for j in np.linspace(0, len(q) - 1, min(4, len(q))).round().astype(int):
                bb = fk.positions[j].double().numpy()
                ax.plot(bb[:, 0], bb[:, 1], bb[:, 2], color="tab:red", lw=1.5, alpha=0.8,
                        label="robot" if j == 0 else None)
                pts.append(bb)
        else:
            mt = mo.tip.double().numpy()
            ax.plot(mt[:, 0], mt[:, 1], mt[:, 2], color="tab:purple", lw=1.2, label="motion (planner)")
            steps = set(np.linspace(0, len(mt) - 1, min(4, len(mt))).round().astype(int).tolist())
            if mo.penetration is not None:
                steps.add(int(mo.penetration.argmax()))
            with torch.no_grad():
                fm = robot.fk(mo.q[sorted(steps)].to(robot.dtype), check_bounds=False)
            depth = task.environment(torch.as_tensor(k)).signed_depth(fm.positions.double())
            deep = (depth > PENETRATION_LIMIT) & BodyMargins().checked(fm.s.double())
            for n_, j in enumerate(sorted(steps)):
                bb = fm.positions[n_].double().numpy()
                ax.plot(bb[:, 0], bb[:, 1], bb[:, 2], color="0.35", lw=1.3, alpha=0.8,
                        label="robot (motion)" if n_ == 0 else None)
                pts.append(bb)
            if bool(deep.any()):
                red = fm.positions.double()[deep].numpy()
                ax.scatter(red[:, 0], red[:, 1], red[:, 2], color="red", s=10,
                           label=f"body > {1e3 * PENETRATION_LIMIT:g} mm in the tissue")
            if mo.penetration is not None:
                label += f"\nmotion: body at most {1e3 * float(mo.penetration.max()):.2f} mm in the tissue"
        _equal(ax, np.concatenate(pts))
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def curves_figure(pred, demo, executed=None, title: str = ""):
    """Figure of predicted ``(B, M, 3)`` vs demonstrated ``(B, M, 3)`` waypoints (and optionally
    executed tips), one 3D panel per curve. Returns the matplotlib figure (not saved)."""
    plt = _plt()
    B = len(pred)
    fig = plt.figure(figsize=(4 * max(B, 1), 4))
    for i in range(B):
        a = fig.add_subplot(1, max(B, 1), i + 1, projection="3d")
        d, p = np.asarray(demo[i]), np.asarray(pred[i])
        a.plot(d[:, 0], d[:, 1], d[:, 2], "o-", color="tab:blue", ms=3, label="demonstrated")
        a.plot(p[:, 0], p[:, 1], p[:, 2], "s--", color="tab:orange", ms=3, label="predicted")
        pts = [d, p]
        if executed is not None:
            e = np.asarray(executed[i])
            a.plot(e[:, 0], e[:, 1], e[:, 2], "-", color="tab:green", label="executed")
            pts.append(e)
        _equal(a, np.concatenate(pts))
        if i == 0:
            a.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def plot_plans(ideal, plans: dict, title: str, path: str | Path) -> Path:
    """Executed tips of several plans ``{name: Plan}`` against the ideal curve ``(P, 3)``; PNG."""
    plt = _plt()
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    ideal = np.asarray(ideal)
    ax.plot(*ideal.T, "k--", lw=1, label="ideal curve")
    pts = [ideal]
    for (name, plan), c in zip(plans.items(), ("tab:red", "tab:green", "tab:blue", "tab:purple")):
        e = plan.executed.numpy()
        ax.plot(*e.T, "o-", color=c, ms=3, lw=1.2, label=f"{name} (executed)")
        pts.append(e)
    _equal(ax, np.concatenate(pts))
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def plot_scores_against_d(summary: dict, path: str | Path, title: str, models=None, ylabel: str = "score (mm)",
                          dashed=(), panel_size=(5.5, 4.2)) -> Path:
    """Scores against the number of training demonstrations D, one panel per task, a line per
    model (``models``, in that order; default every model, sorted): the mean with ± the std of
    the dataset seeds' means. ``summary``: ``(task, model, arch, D) -> {"mean", "std_seeds", ...}`` (m);
    models in ``dashed`` (or starting with ``human``) are drawn dashed (controls and bands)."""
    plt = _plt()
    tasks = sorted({k[0] for k in summary})
    fig, axes = plt.subplots(1, len(tasks), figsize=(panel_size[0] * len(tasks), panel_size[1]), squeeze=False)
    for ax, t in zip(axes[0], tasks):
        names = models if models is not None else sorted({k[1] for k in summary if k[0] == t})
        for m in names:
            ks = sorted((k for k in summary if k[0] == t and k[1] == m), key=lambda k: k[3])
            if not ks:
                continue
            style = dict(ls="--") if m.startswith("human") or m in dashed else {}
            ax.errorbar([k[3] for k in ks], [1e3 * summary[k]["mean"] for k in ks],
                        yerr=[1e3 * summary[k]["std_seeds"] for k in ks], marker="o", capsize=3, label=m, **style)
        ax.set_xlabel("training demonstrations D")
        ax.set_ylabel(ylabel)
        ax.set_title(t, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_score_bars(summary: dict, path: str | Path, title: str) -> Path:
    """Horizontal bars of the scores, one panel per task, a bar per (model, architecture): the
    mean with ± the std of the dataset seeds' means (``summary`` as in :func:`plot_scores_against_d`)."""
    plt = _plt()
    tasks = sorted({k[0] for k in summary})
    fig, axes = plt.subplots(1, len(tasks), figsize=(7 * len(tasks), 4.5), squeeze=False)
    for ax, t in zip(axes[0], tasks):
        ks = sorted((k for k in summary if k[0] == t), key=lambda k: (k[1], k[2]))
        labels = [f"{k[1]} {k[2]}".strip() for k in ks]
        y = np.array([summary[k]["mean"] for k in ks]) * 1e3
        e = np.array([summary[k]["std_seeds"] for k in ks]) * 1e3
        ax.barh(range(len(ks)), y, xerr=e, color="tab:blue", alpha=0.7)
        ax.set_yticks(range(len(ks)))
        ax.set_yticklabels(labels, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("score (mm)")
        ax.set_title(f"{t}: mean ± std over runs", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
