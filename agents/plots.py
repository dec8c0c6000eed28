"""Plots of a recorded run, drawn from its run log only (docs/design.md §2, §7).

Nothing here opens a Zenoh session or needs the run to be alive: every figure is a function of
``runlog.read_run(run_dir)`` (the header's resolved scenario and the step records), so a finished
run, a run cut short and a run recorded on another machine all plot the same way. Figures are
PNG files written with matplotlib's non-interactive Agg backend:

* ``paths.png`` — the agents' paths s_i[t] in the plane, with the scenario's regions (boxes
  clipped to the environment bound |s_d| <= S0, half-planes as shaded polygons), start and end
  markers and the true centroid η[t];
* ``consensus.png`` — the consensus estimates ζ_i[t] and the true centroid η[t] per coordinate
  (the paper's Fig. 2), one panel per coordinate;
* ``certificate.png`` — each agent's planned agent-level robustness, and the certified lower
  bound on P(η satisfies φ_s) against γ_min, with the steps where every agent is certified shaded.

Only the steps for which every agent has a record are drawn (as in the run's summary). The
figures of the other commands are here too: ``audit.png`` (:func:`draw_audit`) and ``sweep.png``
(:func:`draw_sweep`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display, no GUI toolkit; PNG only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from agents.runlog import RunLog, read_run  # noqa: E402
from dpmtl_core.messages import StepRecord  # noqa: E402
from dpmtl_core.metrics import trajectories  # noqa: E402

PATHS = "paths.png"
#: ``dpmtl report DIR --animate``: the paths as they are walked (:func:`draw_animation`).
ANIMATION = "paths.gif"
CONSENSUS = "consensus.png"
CERTIFICATE = "certificate.png"
#: Every file :func:`draw_all` writes, in order.
FILES = (PATHS, CONSENSUS, CERTIFICATE)

DPI = 150
_STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "savefig.dpi": DPI,
}
# Agents: matplotlib's qualitative cycle; regions: muted colours that do not repeat them.
_REGION_COLOURS = ("#7f7f7f", "#bcbd22", "#17becf", "#8c564b", "#e377c2", "#9467bd",
                   "#2ca02c", "#d62728", "#1f77b4", "#ff7f0e")
_CENTROID = dict(color="black", linestyle="--", linewidth=1.4)


def _agent_colour(i: int) -> Any:
    return plt.get_cmap("tab10")(i % 10)


def _coord(d: int) -> str:
    return f"d{d + 1}"


class _Run:
    """What the figures need from a run log: ids, complete-step arrays and per-agent series."""

    def __init__(self, log: RunLog) -> None:
        self.log = log
        sc = log.header["scenario"]
        self.scenario: dict[str, Any] = sc
        self.name = str(sc.get("scenario", {}).get("name", "run"))
        self.agents = [int(a["id"]) for a in sc.get("agents", [])] or sorted(log.header["wire"]["agents"])
        self.n = len(self.agents)
        self.dim = int(sc.get("environment", {}).get("dim", log.header["wire"]["d"]))
        self.bound = float(sc.get("environment", {}).get("bound", 0.0)) or None
        self.tr = trajectories(log.records, self.n)
        self.t = self.tr["t"]
        self.steps = len(self.t)
        last = self.t[-1] if self.steps else -1
        by_agent: dict[int, list[StepRecord]] = {a: [] for a in self.agents}
        for r in log.records:
            if r.t <= last and r.agent in by_agent:
                by_agent[r.agent].append(r)
        self.by_agent = {a: sorted(rs, key=lambda r: r.t) for a, rs in by_agent.items()}
        self.planned = int(sc.get("run", {}).get("steps", self.steps))

    @property
    def subtitle(self) -> str:
        note = f"{self.steps} of {self.planned} steps" if self.steps != self.planned else f"{self.steps} steps"
        if self.log.truncated:
            note += ", log cut"
        return f"{self.name}, seed {self.log.header['seed']}, {note}"


# ------------------------------------------------------------------------------------ regions

def _clip(poly: list[tuple[float, float]], a: Sequence[float], b: float) -> list[tuple[float, float]]:
    """Sutherland–Hodgman: the part of convex polygon ``poly`` where a·x <= b."""
    out: list[tuple[float, float]] = []
    if not poly:
        return out
    def inside(p: tuple[float, float]) -> bool:
        return a[0] * p[0] + a[1] * p[1] <= b + 1e-12
    def cross(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float]:
        fp, fq = a[0] * p[0] + a[1] * p[1] - b, a[0] * q[0] + a[1] * q[1] - b
        s = fp / (fp - fq)
        return (p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1]))
    prev = poly[-1]
    for cur in poly:
        if inside(cur):
            if not inside(prev):
                out.append(cross(prev, cur))
            out.append(cur)
        elif inside(prev):
            out.append(cross(prev, cur))
        prev = cur
    return out


def region_polygon(spec: dict[str, Any], lim: float) -> list[tuple[float, float]]:
    """The region (first two coordinates) clipped to the square |x|, |y| <= lim."""
    square = [(-lim, -lim), (lim, -lim), (lim, lim), (-lim, lim)]
    if "lo" in spec:
        lo = [max(float(v), -lim) for v in spec["lo"][:2]]
        hi = [min(float(v), lim) for v in spec["hi"][:2]]
        if lo[0] >= hi[0] or lo[1] >= hi[1]:
            return []
        return [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
    a = [float(v) for v in spec["a"]]
    return _clip(square, a[:2], float(spec["b"]))


def _num(v: float) -> str:
    if v == math.inf:
        return "∞"
    if v == -math.inf:
        return "−∞"
    return f"{v:g}".replace("-", "−")


def _region_label(name: str, spec: dict[str, Any]) -> str:
    """``R1: [−10, 10] × [−10, 10]`` or ``North: −y ≤ −2``."""
    if "lo" in spec:
        return f"{name}: " + " × ".join(
            f"{'(' if float(l) == -math.inf else '['}{_num(float(l))}, {_num(float(h))}{')' if float(h) == math.inf else ']'}"
            for l, h in zip(spec["lo"], spec["hi"]))
    text = ""
    for c, v in zip((float(x) for x in spec["a"]), ("x", "y", "z")):
        if not c:
            continue
        mag = "" if abs(c) == 1 else f"{abs(c):g}·"
        text += (" − " if c < 0 else " + ") if text else ("−" if c < 0 else "")
        text += mag + v
    return f"{name}: {text} ≤ {_num(float(spec['b']))}"


def region_edges(spec: dict[str, Any], lim: float) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The region's own boundary segments inside the square |x|, |y| <= lim (not the parts that
    lie on the square because a side is infinite or beyond the bound)."""
    if "lo" in spec:
        (x0, y0), (x1, y1) = [float(v) for v in spec["lo"][:2]], [float(v) for v in spec["hi"][:2]]
        cx0, cx1, cy0, cy1 = max(x0, -lim), min(x1, lim), max(y0, -lim), min(y1, lim)
        if cx0 >= cx1 or cy0 >= cy1:
            return []
        edges = []
        if -lim < x0 < lim:
            edges.append(((x0, cy0), (x0, cy1)))
        if -lim < x1 < lim:
            edges.append(((x1, cy0), (x1, cy1)))
        if -lim < y0 < lim:
            edges.append(((cx0, y0), (cx1, y0)))
        if -lim < y1 < lim:
            edges.append(((cx0, y1), (cx1, y1)))
        return edges
    a, b = [float(v) for v in spec["a"][:2]], float(spec["b"])
    # The line a·x = b inside the square: clip the square to a·x <= b and to a·x >= b.
    pts = [p for p in _clip(_clip([(-lim, -lim), (lim, -lim), (lim, lim), (-lim, lim)], a, b + 1e-9),
                                [-a[0], -a[1]], -b + 1e-9)]
    if len(pts) < 2:
        return []
    pts.sort()
    return [(pts[0], pts[-1])]


# ------------------------------------------------------------------------------------ figures

def _draw_regions(ax: Any, run: _Run, lim: float) -> list[Any]:
    """The scenario's regions and the bound on ``ax``; the regions' legend handles."""
    handles: list[Any] = []
    if run.dim >= 2:
        for k, (name, spec) in enumerate(run.scenario.get("regions", {}).items()):
            poly = region_polygon(spec, lim)
            if len(poly) < 3:
                continue
            colour = _REGION_COLOURS[k % len(_REGION_COLOURS)]
            ax.add_patch(Polygon(poly, closed=True, facecolor=colour, alpha=0.10, edgecolor="none", zorder=1))
            for p, q in region_edges(spec, lim):
                ax.plot([p[0], q[0]], [p[1], q[1]], color=colour, linewidth=1.1, linestyle=(0, (4, 2)), zorder=2)
            handles.append(Patch(facecolor=colour, alpha=0.35, edgecolor=colour, label=_region_label(name, spec)))
    if run.bound:
        ax.add_patch(Polygon([(-lim, -lim), (lim, -lim), (lim, lim), (-lim, lim)], closed=True,
                             facecolor="none", edgecolor="0.3", linewidth=0.8, zorder=2))
    return handles


def _draw_scene(ax: Any, run: _Run, lim: float, scale: float = 1.0) -> list[Any]:
    """Regions, bound, paths, start/end markers and the centroid on ``ax``; the region handles."""
    s = run.tr["s"]
    handles = _draw_regions(ax, run, lim)
    if run.steps and run.dim >= 2:
        for idx in range(run.n):
            c = _agent_colour(idx)
            xy = s[:, idx, :2]
            ax.plot(xy[:, 0], xy[:, 1], color=c, linewidth=1.5, marker=".", markersize=3 * scale, zorder=4)
            ax.plot(*xy[0], marker="o", markersize=7 * scale, color=c, markeredgecolor="black", zorder=5)
            ax.plot(*xy[-1], marker="s", markersize=6 * scale, color=c, markeredgecolor="black", zorder=5)
        eta = run.tr["eta"][:, :2]
        ax.plot(eta[:, 0], eta[:, 1], zorder=4, **_CENTROID)
        ax.plot(*eta[0], marker="o", markersize=6 * scale, color="white", markeredgecolor="black", zorder=5)
        ax.plot(*eta[-1], marker="s", markersize=5 * scale, color="white", markeredgecolor="black", zorder=5)
    return handles


def _zoom(ax: Any, run: _Run, lim: float) -> None:
    """An inset close-up of the last steps when the agents end too close together to be told apart
    at the scale of the environment; it goes in the corner that the paths cross least."""
    if run.steps < 2 or run.dim < 2:
        return
    s, eta = run.tr["s"][:, :, :2], run.tr["eta"][:, :2]
    k = max(3, run.steps // 10)
    tail = np.concatenate([s[-k:].reshape(-1, 2), eta[-k:]])
    lo, hi = tail.min(axis=0), tail.max(axis=0)
    half = max(float(np.max(hi - lo)) / 2 * 1.35, 1e-3 * lim)
    if half > 0.12 * lim:
        return
    centre = (lo + hi) / 2
    points = np.concatenate([s.reshape(-1, 2), eta])
    size = 0.38
    best = None
    for fx, fy in ((1, 0), (0, 0), (1, 1), (0, 1)):  # lower right first, then the other corners
        x0 = -lim + fx * (1 - size) * 2 * lim
        y0 = -lim + fy * (1 - size) * 2 * lim
        inside = np.sum((points[:, 0] >= x0) & (points[:, 0] <= x0 + 2 * size * lim)
                        & (points[:, 1] >= y0) & (points[:, 1] <= y0 + 2 * size * lim))
        if best is None or inside < best[0]:
            best = (inside, fx, fy)
    _, fx, fy = best
    margin = 0.04
    ins = ax.inset_axes([margin + fx * (1 - size - 2 * margin), margin + fy * (1 - size - 2 * margin), size, size])
    _draw_scene(ins, run, lim, scale=0.8)
    ins.set_xlim(centre[0] - half, centre[0] + half)
    ins.set_ylim(centre[1] - half, centre[1] + half)
    ins.set_aspect("equal")
    ins.tick_params(labelsize=6.5, length=2, pad=1.5)
    ins.xaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
    ins.yaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
    ins.grid(True, alpha=0.3, linewidth=0.5)
    ins.set_title(f"close-up, t ≥ {int(run.t[-k])}", fontsize=7.5, pad=3)
    ins.set_facecolor("white")
    ax.indicate_inset_zoom(ins, edgecolor="0.35", linewidth=0.8)


def draw_paths(run: _Run, path: Path) -> Path:
    """The agents' paths in the plane with the scenario's regions."""
    s = run.tr["s"]
    lim = run.bound if run.bound else (float(np.max(np.abs(s))) * 1.1 if s.size else 1.0)
    pad = 0.06 * lim
    fig, ax = plt.subplots(figsize=(8.6, 5.6))
    handles = _draw_scene(ax, run, lim)
    agent_handles = [Line2D([], [], color=_agent_colour(i), linewidth=1.5, label=f"agent {a}  s$_{{{a}}}$[t]")
                     for i, a in enumerate(run.agents)]
    agent_handles += [
        Line2D([], [], label="centroid η[t]", **_CENTROID),
        Line2D([], [], linestyle="none", marker="o", markersize=7, color="0.7", markeredgecolor="black",
               label="start (t = 0)"),
        Line2D([], [], linestyle="none", marker="s", markersize=6, color="0.7", markeredgecolor="black",
               label=f"end (t = {int(run.t[-1]) if run.steps else 0})"),
    ]
    if run.bound:
        agent_handles.append(Line2D([], [], color="0.3", linewidth=0.8, label=f"bound |s$_d$| ≤ {run.bound:g}"))
    leg1 = ax.legend(handles=agent_handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), title="trajectories",
                     frameon=False, alignment="left")
    ax.add_artist(leg1)
    if handles:
        ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(1.02, 0.0), title="regions",
                  frameon=False, alignment="left")
    ax.set_xlim(-lim - pad, lim + pad)
    ax.set_ylim(-lim - pad, lim + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("coordinate d1 (state units)")
    ax.set_ylabel("coordinate d2 (state units)")
    ax.set_title(f"Agent paths — {run.subtitle}")
    _zoom(ax, run, lim)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_consensus(run: _Run, path: Path) -> Path:
    """ζ_i[t] and η[t] per coordinate, one panel per coordinate (the paper's Fig. 2)."""
    dims = max(run.dim, 1)
    fig, axes = plt.subplots(dims, 1, figsize=(7.4, 2.5 * dims + 0.8), sharex=True, squeeze=False)
    axes = axes[:, 0]
    zeta, eta, t = run.tr["zeta"], run.tr["eta"], run.t
    for d, ax in enumerate(axes):
        if run.steps:
            for idx, agent in enumerate(run.agents):
                ax.plot(t, zeta[:, idx, d], color=_agent_colour(idx), linewidth=1.2,
                        label=f"ζ$_{{{agent}}}$ (agent {agent})")
            ax.plot(t, eta[:, d], label="η (true centroid)", **_CENTROID)
        ax.set_ylabel(f"{_coord(d)} (state units)")
        ax.set_title(f"coordinate {_coord(d)}: consensus estimates ζ$_{{i,{_coord(d)}}}$[t] and centroid "
                     f"η$_{{{_coord(d)}}}$[t]", loc="left")
    axes[-1].set_xlabel("time step t")
    if run.steps:
        axes[-1].set_xlim(t[0], max(t[-1], t[0] + 1))
        axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(f"Consensus on the centroid — {run.subtitle}", fontsize=10)
    fig.tight_layout(rect=(0, 0.07 if dims == 1 else 0.05, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def _certified_spans(t: np.ndarray, flags: np.ndarray) -> list[tuple[float, float]]:
    """Runs of consecutive True in ``flags`` as [t_start − ½, t_end + ½] spans."""
    spans, start = [], None
    for k, f in enumerate(flags):
        if f and start is None:
            start = k
        if (not f or k == len(flags) - 1) and start is not None:
            end = k if f else k - 1
            spans.append((t[start] - 0.5, t[end] + 0.5))
            start = None
    return spans


def draw_certificate(run: _Run, path: Path) -> Path:
    """Agent-level robustness, and the certified confidence of the system-level spec."""
    sc = run.scenario
    r_min = sc.get("controller", {}).get("r_min")
    gamma = sc.get("system", {}).get("gamma_min")
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.4, 5.8), sharex=True)
    flags = np.zeros(run.steps, bool)
    if run.steps:
        t = run.t
        cert = np.array([[r.certified for r in run.by_agent[a]] for a in run.agents], dtype=bool)
        flags = cert.all(axis=0)
        for x0, x1 in _certified_spans(t, flags):
            for ax in (top, bottom):
                ax.axvspan(x0, x1, color="#2ca02c", alpha=0.10, linewidth=0, zorder=0)
        fell_back = False
        for idx, agent in enumerate(run.agents):
            rs = run.by_agent[agent]
            c = _agent_colour(idx)
            rob = np.array([r.robustness for r in rs], dtype=float)
            rob[~np.isfinite(rob)] = np.nan  # no plan (nan), or a spec that holds whatever (±inf)
            top.plot(t, rob, color=c, linewidth=1.2, marker=".", markersize=3, label=f"agent {agent}")
            fb = np.array([r.fallback is not None for r in rs], dtype=bool)
            if fb.any():
                fell_back = True
                y = np.where(np.isfinite(rob), rob, float(r_min) if r_min is not None else 0.0)
                top.plot(t[fb], y[fb], linestyle="none", marker="x", markersize=6, color=c, zorder=5)
            conf = np.array([r.confidence for r in rs], dtype=float)
            bottom.step(t, conf, where="mid", color=c, linewidth=1.2, label=f"agent {agent}")
        if fell_back:
            top.plot([], [], linestyle="none", marker="x", markersize=6, color="0.3",
                     label="fallback applied")
        top.set_xlim(t[0] - 0.5, t[-1] + 0.5)
        top.xaxis.set_major_locator(MaxNLocator(integer=True))
    if r_min is not None:
        top.axhline(float(r_min), color="0.25", linestyle=":", linewidth=1.2, label=f"r$_{{min}}$ = {float(r_min):g}")
    if gamma is not None:
        bottom.axhline(float(gamma), color="0.25", linestyle="-.", linewidth=1.0,
                       label=f"γ$_{{min}}$ = {float(gamma):g}")
    top.ticklabel_format(axis="y", useOffset=False)
    lo_y, hi_y = top.get_ylim()
    span = max(hi_y - lo_y, 0.5 * abs(float(r_min)) if r_min is not None else 0.1, 1e-6)
    if hi_y - lo_y < span:
        mid = (hi_y + lo_y) / 2
        top.set_ylim(mid - span, mid + span)
    top.set_ylabel("robustness (state units)")
    top.set_title("agent-level spec φ$_i$: robustness of the planned trajectory at j = 0", loc="left")
    bottom.set_ylabel("certified P(η ⊨ φ$_s$)")
    bottom.set_ylim(-0.03, 1.03)
    bottom.set_xlabel("time step t")
    bottom.set_title("system-level spec φ$_s$: certified lower bound on its probability", loc="left")
    handles, labels = top.get_legend_handles_labels()
    extra = [h for h, l in zip(*bottom.get_legend_handles_labels()) if l.startswith("γ")]
    handles += extra
    labels += [h.get_label() for h in extra]
    if flags.any():
        handles.append(Patch(facecolor="#2ca02c", alpha=0.25, label="certified (every agent)"))
        labels.append("certified (every agent)")
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(f"Specifications and certificate — {run.subtitle}", fontsize=10)
    rows = math.ceil(len(labels) / 4) if labels else 0
    fig.tight_layout(rect=(0, 0.035 * rows + 0.01, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_all(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Read ``run_dir``'s log and write :data:`FILES` into it; returns their paths."""
    run_dir = Path(run_dir)
    run = _Run(read_run(run_dir))
    with plt.rc_context(_STYLE):
        return [draw_paths(run, run_dir / PATHS), draw_consensus(run, run_dir / CONSENSUS),
                draw_certificate(run, run_dir / CERTIFICATE)]


def _limit(run: _Run) -> float:
    s = run.tr["s"]
    return run.bound if run.bound else (float(np.max(np.abs(s))) * 1.1 if s.size else 1.0)


def draw_animation(run_dir: str | os.PathLike[str], frames: int = 40, dpi: int = 60, fps: int = 8) -> Path:
    """``paths.gif`` in ``run_dir``: the agents (dots and their paths so far) and the true
    centroid η moving through the regions, with each ζ_i as a disc whose half-axes are the error
    bound ρ_d[t] of docs/theory.md §3 (the centre is agent i's estimate of η). ``frames`` steps, evenly spaced from the first to the last
    whole step; a GIF (matplotlib's Pillow writer), small by default."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Ellipse

    run_dir = Path(run_dir)
    run = _Run(read_run(run_dir))
    if run.steps == 0 or run.dim < 2:
        raise ValueError("no whole step in the plane to animate")
    s, eta, zeta = run.tr["s"][:, :, :2], run.tr["eta"][:, :2], run.tr["zeta"][:, :, :2]
    rho = np.array([[r.rho[0], r.rho[1]] for r in run.by_agent[run.agents[0]]])
    ks = np.unique(np.linspace(0, run.steps - 1, max(1, min(frames, run.steps))).round().astype(int))
    lim = _limit(run)
    with plt.rc_context(_STYLE):
        fig, ax = plt.subplots(figsize=(5.0, 5.0))
        _draw_regions(ax, run, lim)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xlabel("d1 (state units)")
        ax.set_ylabel("d2 (state units)")
        paths, dots, discs = [], [], []
        for idx, a in enumerate(run.agents):
            c = _agent_colour(idx)
            paths.append(ax.plot([], [], color=c, linewidth=1.2, zorder=4)[0])
            dots.append(ax.plot([], [], marker="o", markersize=6, color=c, markeredgecolor="black", zorder=6,
                                linestyle="none", label=f"agent {a}")[0])
            discs.append(ax.add_patch(Ellipse((0, 0), 0, 0, facecolor=c, alpha=0.15, edgecolor=c, linewidth=0.8,
                                              zorder=3)))
        centroid = ax.plot([], [], zorder=5, **_CENTROID)[0]
        centre = ax.plot([], [], marker="s", markersize=5, color="white", markeredgecolor="black", zorder=6,
                         linestyle="none", label="centroid η")[0]
        ax.plot([], [], marker="o", markersize=9, color="0.6", alpha=0.3, linestyle="none", label="ζ_i ± ρ")
        ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
        title = ax.set_title("")

        def frame(k: int) -> list[Any]:
            for idx in range(run.n):
                paths[idx].set_data(s[: k + 1, idx, 0], s[: k + 1, idx, 1])
                dots[idx].set_data([s[k, idx, 0]], [s[k, idx, 1]])
                discs[idx].set_center((zeta[k, idx, 0], zeta[k, idx, 1]))
                discs[idx].width, discs[idx].height = 2 * rho[k, 0], 2 * rho[k, 1]
            centroid.set_data(eta[: k + 1, 0], eta[: k + 1, 1])
            centre.set_data([eta[k, 0]], [eta[k, 1]])
            title.set_text(f"{run.name}, t = {int(run.t[k])}")
            return [*paths, *dots, *discs, centroid, centre, title]

        fig.tight_layout()
        path = run_dir / ANIMATION
        FuncAnimation(fig, frame, frames=list(ks), blit=False).save(path, writer=PillowWriter(fps=fps), dpi=dpi)
        plt.close(fig)
    return path


__all__ = ["ANIMATION", "CERTIFICATE", "CONSENSUS", "FILES", "PATHS", "draw_all", "draw_animation"]


# -- the figures of dpmtl audit and dpmtl sweep ---------------------------------------------


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def draw_audit(results: Sequence[Any], path: Path) -> Path:
    """``audit.png``: per agent, β against α for each attack, the (ε, δ) region's boundary and G_μ."""
    from dpmtl_core.audit import gaussian_tradeoff

    fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 3.6), squeeze=False)
    alpha = np.linspace(0, 1, 401)
    for ax, r in zip(axes[0], results):
        boundary = np.maximum.reduce([np.zeros_like(alpha), 1 - r.delta - np.exp(r.epsilon_claimed) * alpha,
                                      np.exp(-r.epsilon_claimed) * (1 - r.delta - alpha)])
        ax.fill_between(alpha, 0, boundary, color="0.85", label=f"excluded by ({r.epsilon_claimed:.2f}, {r.delta:g})")
        ax.plot(alpha, gaussian_tradeoff(r.mu, alpha), "k--", lw=1, label=f"G_mu, mu = {r.mu:.2f}")
        for a in r.attacks:
            ax.plot(*a.curve, lw=1.2, label=f"{a.name}: eps_lb {a.epsilon_lower_bound:.2f}")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="false positive rate", ylabel="false negative rate",
               title=f"agent {r.agent} ({r.mechanism}, {r.consensus_input})")
        ax.set_aspect("equal")
        ax.legend(fontsize=6, loc="upper right")
    return _save(fig, path)


def draw_sweep(per_point: list[dict[str, Any]], varied: list[str], path: Path) -> Path:
    """``sweep.png``: each metric of :data:`~dpmtl_core.sweep.PLOTTED` against the first varied
    key, one line per combination of the other keys, the 95 % intervals as bands."""
    from dpmtl_core.sweep import PLOTTED

    x_key, others = varied[0], varied[1:]
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(3.8 * len(PLOTTED), 3.4), squeeze=False)
    groups: dict[tuple, list[dict]] = {}
    for row in per_point:
        groups.setdefault(tuple(row[k] for k in others), []).append(row)
    numeric = all(isinstance(r[x_key], (int, float)) and not isinstance(r[x_key], bool) for r in per_point)
    labels = sorted({repr(r[x_key]) for r in per_point}) if not numeric else None
    for ax, metric in zip(axes[0], PLOTTED):
        for group, rows in groups.items():
            rows = sorted(rows, key=lambda r: r[x_key] if numeric else repr(r[x_key]))
            x = np.array([r[x_key] if numeric else labels.index(repr(r[x_key])) for r in rows], dtype=float)
            y = np.array([r[metric] for r in rows], dtype=float)
            lo = np.array([r[f"{metric}_lo"] for r in rows], dtype=float)
            hi = np.array([r[f"{metric}_hi"] for r in rows], dtype=float)
            name = ", ".join(f"{k}={v}" for k, v in zip(others, group)) or None
            line, = ax.plot(x, y, marker="o", ms=3, label=name)
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        if numeric and len({r[x_key] for r in per_point}) > 2 and min(r[x_key] for r in per_point) > 0:
            ax.set_xscale("log")
        if labels:
            ax.set_xticks(range(len(labels)), labels)
        ax.set(xlabel=x_key, title=metric.replace("_", " "))
        if others:
            ax.legend(fontsize=6)
    return _save(fig, path)


#: What ``async.png`` draws (:func:`draw_async`): the sweep metric and its panel title.
ASYNC_PLOTTED = (("est_error", "estimation error |ζ − η| (mean)"),
                 ("rho_coverage", "ρ coverage: |ζ − η| ≤ ρ at (t ≥ 1, i)"),
                 ("rho_max_ratio", "worst |ζ − η| / ρ"))


def _sweep_tables(out: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(points.csv, results.csv) of the sweep directory ``out``, numbers as floats."""
    import csv

    def read(name: str) -> list[dict[str, Any]]:
        with open(Path(out) / name, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        for r in rows:
            for k, v in r.items():
                with_number = v.replace(".", "", 1).replace("-", "", 1).replace("e", "", 1).isdigit()
                r[k] = float(v) if with_number else (math.nan if v == "" else v)
        return rows

    return read("points.csv"), read("results.csv")


def draw_async(loss_dir: Path, jitter_dir: Path, lockstep_dir: Path, path: Path, period_s: float = 1.0) -> Path:
    """``docs/async.png``: free-running runs (``sweep --clock virtual``) against message loss
    (the sweep in ``loss_dir``, varying ``network.loss``) and against jitter (``jitter_dir``,
    varying ``network.jitter_s``, drawn in periods of ``period_s``), one row each, with the
    metrics of :data:`ASYNC_PLOTTED`: the mean over seeds with its 95 % interval as a band, each
    seed's run as a dot, and the lock-step sweep in ``lockstep_dir`` (one point, no ``--vary``)
    as a dashed line with its interval as a grey band. Bands are clipped to the metric's range; the
    coverage axis is zoomed to [0.98, 1] when every run is above 0.98."""
    lock_points, _ = _sweep_tables(lockstep_dir)
    (lock,) = lock_points
    rows = [(loss_dir, "network.loss", "message loss (probability per message)", 1.0),
            (jitter_dir, "network.jitter_s", "jitter (periods; latency 0)", period_s)]
    with plt.rc_context(_STYLE):
        fig, axes = plt.subplots(len(rows), len(ASYNC_PLOTTED), figsize=(3.4 * len(ASYNC_PLOTTED), 2.7 * len(rows)),
                                 squeeze=False)
        for ax_row, (out, key, label, unit) in zip(axes, rows):
            points, results = _sweep_tables(out)
            points = sorted(points, key=lambda r: r[key])
            x = np.array([r[key] for r in points]) / unit
            seeds = sorted({r["seed"] for r in results})
            for ax, (metric, title) in zip(ax_row, ASYNC_PLOTTED):
                floor, ceiling = (0.0, 1.0) if metric == "rho_coverage" else (0.0, math.inf)

                def clip(v: Any) -> np.ndarray:
                    return np.clip(np.array(v, dtype=float), floor, ceiling)

                ax.axhspan(*clip([lock[f"{metric}_lo"], lock[f"{metric}_hi"]]), color="0.5", alpha=0.15, lw=0)
                ax.axhline(lock[metric], color="0.3", ls="--", lw=1, label=f"lock-step ({len(seeds)} seeds)")
                y = np.array([r[metric] for r in points])
                line, = ax.plot(x, y, marker="o", ms=3, lw=1.5, label="free-running, mean")
                ax.fill_between(x, clip([r[f"{metric}_lo"] for r in points]), clip([r[f"{metric}_hi"] for r in points]),
                                color=line.get_color(), alpha=0.12, lw=0, label="95 % interval")
                for k, seed in enumerate(seeds):
                    mine = sorted((r[key] / unit, r[metric]) for r in results if r["seed"] == seed)
                    ax.plot(*zip(*mine), color=line.get_color(), lw=0.6, alpha=0.5,
                            label="one seed" if k == 0 else None)
                ax.set(xlabel=label, title=title)
                if metric == "rho_coverage":       # zoomed in where every run is near 1
                    low = min([lock[metric], *(r[metric] for r in results)])
                    ax.set_ylim(*((0.98, 1.002) if low >= 0.98 else (-0.05, 1.05)))
                else:
                    ax.set_ylim(bottom=0)
                if metric == "rho_max_ratio":
                    ax.axhline(1.0, color="C3", ls=":", lw=1, label="the bound ρ")
                    ax.legend(fontsize=6, loc="upper right", handles=ax.get_lines()[-1:])
            ax_row[0].legend(fontsize=6, loc="upper right")
        fig.tight_layout()
        fig.savefig(path, dpi=92)
        plt.close(fig)
    return path
