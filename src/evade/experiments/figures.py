"""Every figure of evade (PNG), each written atomically through `save_figure`.

- One engagement: 3D trajectories, relative distance against time (the paper's Fig. 4), and the
  commands and pursuer angles against time (`plot_engagement`).
- Training: the PPO sweep's curves (`plot_sweep_curves`, Fig. 9's PPO part) and PPO, SAC and DDPG on
  one pair of axes (`plot_fig9`).
- The ES refinement: the successful attempts (`plot_evolution`, Fig. 10), the PPO and refined agents'
  commands (`plot_refined_commands`, Fig. 11) and the strategies at equal budgets (`plot_strategies`).
- Robustness: evasion distance over initial range x aspect (`plot_heatmap`), and a policy against the
  per-engagement optimum over range x aspect bins (`plot_reference_heatmap`).

Figures take the numbers they draw as arguments (the capture radius from the scenario, never a
constant here); reading run folders is the caller's business, except the episodes.csv files of the
training curves, which the plots read themselves.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evade.engagement.simulate import Trajectory  # noqa: E402
from evade.files import atomic_write_with  # noqa: E402


def launch_coordinates(scenario, r_m: np.ndarray) -> np.ndarray:
    """Geocentric positions (T, 3) as (downrange x_L, up y_L, cross-range z_L) from the launch-frame
    origin, in metres."""
    axes = np.asarray(scenario.params.launch_axes)
    origin = float(scenario.config.earth.radius_m) * axes[:, 1]
    return (r_m - origin) @ axes


def save_figure(fig, path: str | Path) -> Path:
    """Write `fig` to `path` as PNG (atomically: `evade.files.atomic_write_with`) and close it."""
    try:
        return atomic_write_with(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight"))
    finally:
        plt.close(fig)


def plot_trajectories(scenario, traj: Trajectory, path: Path, title: str = "") -> Path:
    e = launch_coordinates(scenario, np.asarray(traj.states.r_e))
    p = launch_coordinates(scenario, np.asarray(traj.states.r_p))
    fig = plt.figure(figsize=(7, 5.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(e[:, 0], e[:, 2], e[:, 1], label="EFV (escape)", color="tab:blue")
    ax.plot(p[:, 0], p[:, 2], p[:, 1], label="PFV (pursuit, PN)", color="tab:red")
    ax.scatter(*e[0, [0, 2, 1]], color="tab:blue", marker="o")
    ax.scatter(*p[0, [0, 2, 1]], color="tab:red", marker="o")
    ax.scatter(*e[-1, [0, 2, 1]], color="k", marker="x", label="closest approach")
    ax.set_xlabel("downrange x_L (m)")
    ax.set_ylabel("cross-range z_L (m)")
    ax.set_zlabel("height y_L (m)")
    ax.set_title(title or "Trajectories")
    ax.legend(loc="upper left")
    return save_figure(fig, path)


def plot_distance(traj: Trajectory, path: Path, capture_radius_m: float, title: str = "") -> Path:
    d = np.linalg.norm(np.asarray(traj.states.r_e) - np.asarray(traj.states.r_p), axis=1)
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(10, 3.8))
    for a in (ax, zoom):
        a.plot(traj.t_s, d, color="tab:purple")
        a.axhline(capture_radius_m, color="k", ls="--", lw=0.8, label=f"capture radius {capture_radius_m:g} m")
        a.set_xlabel("time (s)")
        a.set_ylabel("relative distance (m)")
        a.grid(alpha=0.3)
    n = max(len(d) // 8, 2)
    zoom.set_xlim(traj.t_s[-n], traj.t_s[-1])
    zoom.set_ylim(0, max(d[-n:].max(), capture_radius_m * 1.5))
    zoom.set_title(f"last {traj.t_s[-1] - traj.t_s[-n]:.2f} s: evasion distance "
                   f"{traj.outcome['evasion_distance_m']:.3f} m")
    ax.set_title(title or "Relative distance")
    ax.legend()
    return save_figure(fig, path)


def plot_commands(traj: Trajectory, path: Path, title: str = "") -> Path:
    efv = np.degrees(np.asarray(traj.states.efv_cmd))
    pfv = np.degrees(np.asarray(traj.states.pfv_cmd))
    t = traj.t_s
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    a1.plot(t, efv[:, 0], label="angle of attack")
    a1.plot(t, efv[:, 1], label="heel angle")
    a1.set_ylabel("EFV command (deg)")
    a1.set_title(title or "Commands")
    # The PFV's PN commands of step i are recorded at t_i; t_0 carries Table 4's values.
    a2.plot(t, pfv[:, 0], label="angle of attack", color="tab:red")
    a2.plot(t, pfv[:, 1], label="sideslip", color="tab:orange")
    a2.set_ylabel("PFV PN command (deg)")
    a2.set_xlabel("time (s)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend()
    return save_figure(fig, path)


def plot_engagement(scenario, traj: Trajectory, out_dir: Path, name: str, title: str = "") -> list[Path]:
    """All three figures of one engagement, as out_dir/<name>_{trajectory,distance,commands}.png."""
    out_dir = Path(out_dir)
    radius = scenario.config.simulation.capture_radius_m
    return [
        plot_trajectories(scenario, traj, out_dir / f"{name}_trajectory.png", title),
        plot_distance(traj, out_dir / f"{name}_distance.png", radius, title),
        plot_commands(traj, out_dir / f"{name}_commands.png", title),
    ]


# --------------------------------------------------------------------------------------------------
# Training curves (the paper's Fig. 9).


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """The 'valid' moving average over `window` values (the whole series if it is shorter)."""
    w = min(window, len(x))
    return np.convolve(x, np.ones(w) / w, "valid") if w else x


def _episodes(csv_path: Path):
    """An episodes.csv as a structured array, or None when it is missing or holds no episode."""
    if not Path(csv_path).exists():
        return None
    data = np.atleast_1d(np.genfromtxt(csv_path, delimiter=",", names=True))
    return None if data.size == 0 or data.dtype.names is None else data


SWEEP_COLORS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#D55E00", "#56B4E9")
"""Okabe & Ito's colour-blind-safe palette, less yellow (faint on white) and black (the capture
radius line): one colour per training curve, or per architecture in the full sweep (six)."""


def plot_sweep_curves(path: Path, curves: list[dict], capture_radius_m: float, window: int = 20,
                      title: str = "") -> Path:
    """Evasion distance and residual velocity per training episode, moving average over `window`
    episodes, one line per curve (the paper's Fig. 9, PPO part). Each curve is a dict: `episodes`
    (its episodes.csv), `label`, `group` (e.g. the architecture's index: the colour when there are
    more curves than `SWEEP_COLORS`, else each curve has its own), `lr0` and `k` (dashed below
    l_B = 1e-3, thick for k != 2). The dotted line is the capture radius."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    # One colour per curve while the palette lasts (the quick preset's four configurations share one
    # architecture); beyond it one per architecture group. Line style tells lr0, width k, never shade.
    by_curve = len(curves) <= len(SWEEP_COLORS)
    for i, c in enumerate(curves):
        data = _episodes(c["episodes"])
        if data is None or data.size < 2:
            continue
        w = min(window, data.size)
        color = SWEEP_COLORS[(i if by_curve else c["group"]) % len(SWEEP_COLORS)]
        style = dict(color=color, lw=1.1 if c["k"] == 2 else 1.9, ls="-" if c["lr0"] >= 1e-3 else "--")
        for ax, key in zip(axes, ("evasion_distance_m", "residual_velocity_mps")):
            ax.plot(data["episode"][w - 1:], moving_average(data[key], w), **style,
                    label=c["label"] if key == "evasion_distance_m" else None)
    axes[0].axhline(capture_radius_m, color="k", lw=0.8, ls=":")
    axes[0].set_ylabel("evasion distance (m)")
    axes[1].set_ylabel("residual velocity (m/s)")
    axes[1].set_xlabel("training episode")
    axes[0].set_title(title or f"PPO training curves (moving average of {window} episodes, seed 0)")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=6, ncol=3, loc="upper left")
    else:
        axes[0].text(0.5, 0.5, "no finished training episode yet", transform=axes[0].transAxes, ha="center")
    return save_figure(fig, path)


LEARNER_COLORS = {"ppo": "tab:blue", "sac": "tab:orange", "ddpg": "tab:green"}


def plot_fig9(path: Path, episodes: dict[str, Path], capture_radius_m: float, window: int = 20) -> Path:
    """The paper's Fig. 9: (a) evasion distance and (b) residual velocity of every training episode,
    the learners (name -> episodes.csv) on one pair of axes each; faint the episodes, solid their
    moving average, dotted the capture radius."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for algo, csv_path in episodes.items():
        data = _episodes(csv_path)
        if data is None:
            continue
        color = LEARNER_COLORS.get(algo)
        for ax, key in zip(axes, ("evasion_distance_m", "residual_velocity_mps")):
            ax.plot(data["episode"], data[key], color=color, lw=0.4, alpha=0.25)
            w = min(window, data.size)
            ax.plot(data["episode"][w - 1:], moving_average(data[key], w), color=color, lw=1.4,
                    label=f"{algo.upper()} ({data.size} episodes)" if key == "evasion_distance_m" else None)
    axes[0].axhline(capture_radius_m, color="k", lw=0.8, ls=":", label=f"{capture_radius_m:g} m (escape)")
    axes[0].set_ylabel("evasion distance (m)")
    axes[0].set_title(f"(a) evasion distance per training episode (solid: moving average of {window})")
    axes[1].set_ylabel("residual velocity (m/s)")
    axes[1].set_title("(b) residual velocity per training episode")
    axes[1].set_xlabel("training episode")
    axes[0].legend(loc="best", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------------
# The ES refinement (the paper's Figs. 10 and 11).


ANNOTATE_MAX = 15
"""Successes up to this many are labelled with their evasion distance in Fig. 10."""


def plot_evolution(record: list[dict], path: Path, title: str = "", attempts: int | None = None,
                   paper: list[dict] | None = None, paper_attempts: int | None = None,
                   paper_label: str = "paper") -> Path:
    """The residual velocity of the successful attempts (dicts with `attempt`, `evasion_distance_m`,
    `residual_velocity_mps`; attempt 0 the start) against their attempt index (Fig. 10), as a step
    line of the best so far with a marker at each success, out to `attempts`. With `paper` (the
    paper's record, e.g. Table 7, of `paper_attempts` attempts) the two side by side."""
    fig, axes = plt.subplots(1, 2 if paper else 1, figsize=(11 if paper else 7, 4), squeeze=False)
    series = [("evade" if paper else "", record, attempts)]
    if paper:
        series.append((paper_label, paper, paper_attempts))
    for ax, (label, rows, total) in zip(axes[0], series):
        x = [r["attempt"] for r in rows]
        v = [r["residual_velocity_mps"] for r in rows]
        end = max(total or x[-1], x[-1])
        ax.step(x + [end], v + [v[-1]], where="post", color="tab:blue", lw=1)
        ax.plot(x, v, "o", color="tab:blue", ms=4)
        if len(rows) <= ANNOTATE_MAX:
            for xi, vi, r in zip(x, v, rows):
                ax.annotate(f"{r['evasion_distance_m']:.2f} m", (xi, vi), textcoords="offset points",
                            xytext=(3, -10), fontsize=6, color="0.35")
        ax.set_xscale("symlog", linthresh=10)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_xlabel("attempt (0: the PPO agent)")
        ax.set_ylabel("residual velocity (m/s)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.suptitle(title or "Successful evolution attempts (Fig. 10)")
    return save_figure(fig, path)


def plot_refined_commands(start_traj: Trajectory, refined_traj: Trajectory, path: Path, title: str = "") -> Path:
    """The EFV's commands (angle of attack, heel) under the PPO agent and the refined one (Fig. 11)."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for traj, label, style in ((start_traj, "PPO", {"color": "tab:gray", "ls": "--"}),
                               (refined_traj, "ES-enhanced PPO", {"color": "tab:blue"})):
        cmd = np.degrees(np.asarray(traj.states.efv_cmd))
        o = traj.outcome
        name = f"{label}: {o['evasion_distance_m']:.3f} m, {o['residual_velocity_mps']:.3f} m/s"
        axes[0].plot(traj.t_s, cmd[:, 0], label=name, **style)
        axes[1].plot(traj.t_s, cmd[:, 1], label=name, **style)
    axes[0].set_ylabel("angle of attack command (deg)")
    axes[1].set_ylabel("heel angle command (deg)")
    axes[1].set_xlabel("time (s)")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    axes[0].set_title(title or "Guidance commands, PPO and ES-enhanced PPO (Fig. 11)")
    return save_figure(fig, path)


def plot_strategies(path: Path, series: list[tuple[str, list[dict], int]]) -> Path:
    """Best-so-far escaping residual velocity against evaluations, one step line per (strategy, its
    successful attempts as in `plot_evolution`, its evaluations)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, rec, evaluations in series:
        x = [a["attempt"] for a in rec] + [evaluations]
        v = [a["residual_velocity_mps"] for a in rec]
        ax.step(x, v + [v[-1]], where="post", label=label)
    ax.set_xlabel("evaluations")
    ax.set_ylabel("best escaping residual velocity (m/s)")
    ax.set_title("Strategies at equal budgets: best so far")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------------
# Robustness.


def plot_heatmap(path: Path, ranges_m: np.ndarray, aspects_deg: np.ndarray, distance_m: np.ndarray,
                 crashed: np.ndarray, capture_radius_m: float, title: str = "") -> Path:
    """Evasion distance over initial range x aspect (distance_m and crashed of shape (ranges, aspects)),
    with the escape contour at the capture radius."""
    from matplotlib.colors import TwoSlopeNorm

    r = float(capture_radius_m)
    fig, ax = plt.subplots(figsize=(7, 4.8))
    # The colour scale turns at the capture radius: red captured, green escaped, whatever the extremes.
    norm = TwoSlopeNorm(vmin=min(float(distance_m.min()), 0.0), vcenter=r, vmax=max(float(distance_m.max()), 2.0 * r))
    mesh = ax.pcolormesh(ranges_m / 1000.0, aspects_deg, distance_m.T, shading="nearest", cmap="RdYlGn", norm=norm)
    fig.colorbar(mesh, ax=ax, label="evasion distance (m)")
    if distance_m.min() < r < distance_m.max():
        cs = ax.contour(ranges_m / 1000.0, aspects_deg, distance_m.T, levels=[r], colors="black", linewidths=2)
        ax.clabel(cs, fmt=f"{r:g} m")
    else:
        side = "escapes" if distance_m.min() > r else "is captured"
        ax.text(0.02, 0.02, f"every cell {side}: no {r:g} m contour", transform=ax.transAxes,
                fontsize=9, bbox={"facecolor": "white", "alpha": 0.8})
    if crashed.any():
        i, j = np.nonzero(crashed)
        ax.scatter(ranges_m[i] / 1000.0, aspects_deg[j], marker="x", color="red", label="crash")
        ax.legend(loc="upper right")
    ax.set_xlabel("initial range (km)")
    ax.set_ylabel("aspect (deg)")
    ax.set_title(title or "evasion distance (other factors nominal)")
    return save_figure(fig, path)


def plot_reference_heatmap(path: Path, range_edges_m: np.ndarray, aspect_edges_deg: np.ndarray, rate: np.ndarray,
                           ratio: np.ndarray, escapable: np.ndarray, title: str = "") -> Path:
    """A policy against the per-engagement optimum over initial range x aspect bins (arrays of shape
    (ranges, aspects); NaN where a cell has nothing to show): the share of the escapable engagements
    it escapes, and its mean v_policy / v_optimal over those, each cell labelled with its value and,
    in brackets, its number of escapable engagements."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    r_km = np.asarray(range_edges_m, float) / 1000.0
    a = np.asarray(aspect_edges_deg, float)
    panels = ((rate, "escapable escape rate", (0.0, 1.0)), (ratio, "v_policy / v_optimal", (0.5, 1.0)))
    for ax, (values, label, (lo, hi)) in zip(axes, panels):
        values = np.asarray(values, float)
        mesh = ax.pcolormesh(r_km, a, np.ma.masked_invalid(values).T, cmap="RdYlGn", vmin=lo, vmax=hi)
        fig.colorbar(mesh, ax=ax, label=label)
        for i, j in np.ndindex(values.shape):
            x, y = 0.5 * (r_km[i] + r_km[i + 1]), 0.5 * (a[j] + a[j + 1])
            text = "-" if np.isnan(values[i, j]) else f"{values[i, j]:.2f}"
            ax.text(x, y, f"{text}\n({int(escapable[i, j])})", ha="center", va="center", fontsize=8)
        ax.set_xlabel("initial range (km)")
        ax.set_title(label)
    axes[0].set_ylabel("aspect (deg)")
    fig.suptitle(title or "against the per-engagement optimum", fontsize=10)
    return save_figure(fig, path)
