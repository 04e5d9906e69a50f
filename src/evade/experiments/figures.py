"""Figures of one engagement (PNG): 3D trajectories, relative distance against time (the paper's
Fig. 4), and the commands and pursuer angles against time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evade.engagement.simulate import Trajectory  # noqa: E402


def launch_coordinates(scenario, r_m: np.ndarray) -> np.ndarray:
    """Geocentric positions (T, 3) as (downrange x_L, up y_L, cross-range z_L) from the launch-frame
    origin, in metres."""
    axes = np.asarray(scenario.params.launch_axes)
    origin = float(scenario.config.earth.radius_m) * axes[:, 1]
    return (r_m - origin) @ axes


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)
    return path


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
    return _save(fig, path)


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
    return _save(fig, path)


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
    return _save(fig, path)


def plot_engagement(scenario, traj: Trajectory, out_dir: Path, name: str, title: str = "") -> list[Path]:
    """All three figures of one engagement, as out_dir/<name>_{trajectory,distance,commands}.png."""
    out_dir = Path(out_dir)
    radius = scenario.config.simulation.capture_radius_m
    return [
        plot_trajectories(scenario, traj, out_dir / f"{name}_trajectory.png", title),
        plot_distance(traj, out_dir / f"{name}_distance.png", radius, title),
        plot_commands(traj, out_dir / f"{name}_commands.png", title),
    ]
