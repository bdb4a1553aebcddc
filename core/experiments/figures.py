"""The experiments' figures, drawn with matplotlib's Agg backend (no display) and returned as PNG bytes.

Each figure states its units on the axes and says in its title what was run, so a PNG read on its
own still tells what it shows.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before pyplot: a server or a CI machine has no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 120
COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]  # the default ten-colour cycle


def _png(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(figure)
    return buffer.getvalue()


def solved_fractions(sigmas_m_s: Sequence[float], ours: Mapping[int, Sequence[float]], path: Mapping[int, Sequence[float]],
                     title: str) -> bytes:
    """Solved fraction against the initial-velocity sigma, one colour per fleet size: ours solid, PATH's dashed."""
    figure, axis = plt.subplots(figsize=(7.5, 4.2))
    for index, (n_robots, fractions) in enumerate(sorted(ours.items())):
        color = COLORS[index % len(COLORS)]
        axis.plot(sigmas_m_s, 100 * np.asarray(fractions, float), "-o", color=color, lw=2, ms=4, label=f"N = {n_robots}, Keepout")
        if n_robots in path:
            reference = np.asarray(path[n_robots], float)
            axis.plot(sigmas_m_s[: len(reference)], 100 * reference, "--", color=color, lw=1.5, alpha=0.8, label=f"N = {n_robots}, PATH")
    axis.set_xlabel("initial velocity noise, standard deviation σv (m/s)")
    axis.set_ylabel("trials solved (%)")
    axis.set_ylim(-3, 103)
    axis.grid(alpha=0.3)
    axis.set_title(title, fontsize=10)
    axis.legend(fontsize=8, ncol=2, loc="lower left")
    return _png(figure)


def feasible_and_solved(sigmas_m_s: Sequence[float], solved: Mapping[int, Sequence[float]], infeasible: Mapping[int, Sequence[float]],
                        title: str) -> bytes:
    """Per fleet size: the solved fraction and the certified-infeasible fraction (they sum to 1 when nothing failed)."""
    figure, axis = plt.subplots(figsize=(7.5, 4.2))
    for index, n_robots in enumerate(sorted(solved)):
        color = COLORS[index % len(COLORS)]
        axis.plot(sigmas_m_s, 100 * np.asarray(solved[n_robots], float), "-o", color=color, lw=2, ms=4, label=f"N = {n_robots}, solved")
        axis.plot(sigmas_m_s, 100 * np.asarray(infeasible[n_robots], float), ":s", color=color, lw=1.5, ms=3,
                  label=f"N = {n_robots}, certified infeasible")
    axis.set_xlabel("initial velocity noise, standard deviation σv (m/s)")
    axis.set_ylabel("trials (%)")
    axis.set_ylim(-3, 103)
    axis.grid(alpha=0.3)
    axis.set_title(title, fontsize=10)
    axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _png(figure)


def _ribbon(axis, sigmas_m: Sequence[float], samples: Sequence[Any], color, marker: str) -> None:
    """Per sigma, the samples' interquartile range as a ribbon and their median as dots (NaN where none is finite)."""
    q1, median, q3 = (np.array([np.nanpercentile(s, q) if np.isfinite(s).any() else np.nan for s in samples]) for q in (25, 50, 75))
    axis.fill_between(sigmas_m, q1, q3, color=color, alpha=0.25, lw=0, label="interquartile range")
    axis.plot(sigmas_m, median, marker, color=color, ms=5, label="median")


def _against_noise(axis, ylabel: str) -> None:
    axis.set_xlabel("observation noise σ (m, m/s)")
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)


def parameter_bands(sigmas_m: Sequence[float], omegas: Sequence[Any], rhos: Sequence[Any],
                    truth: tuple[float, float], title: str) -> bytes:
    """Learned omega and rho against the noise sigma: median dots, interquartile ribbons, truth dotted."""
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, samples, true, label in ((left, omegas, truth[0], "learned ω (rad/s)"), (right, rhos, truth[1], "learned ρ (m)")):
        _ribbon(axis, sigmas_m, samples, COLORS[0], "o")
        axis.axhline(true, color="k", ls=":", lw=1.5, label=f"truth {true:g}")
        _against_noise(axis, label)
    figure.suptitle(title, fontsize=10)
    return _png(figure)


def reconstruction_errors(sigmas_m: Sequence[float], errors_m2: Sequence[Any], title: str) -> bytes:
    """D (mean squared position error of the learned equilibrium against the truth's) against sigma."""
    figure, axis = plt.subplots(figsize=(6.5, 3.8))
    _ribbon(axis, sigmas_m, errors_m2, COLORS[1], "o-")
    _against_noise(axis, "reconstruction error D (m²)")
    axis.set_title(title, fontsize=10)
    return _png(figure)


def error_against_bound(sigmas_m: Sequence[float], median_abs_error: Sequence[float], bound_median: Sequence[float] | None,
                        title: str) -> bytes:
    """Median |omega error| against sigma, beside an efficient estimator's median (0.674 x the Cramér–Rao sd)."""
    figure, axis = plt.subplots(figsize=(6.5, 3.8))
    axis.plot(sigmas_m, median_abs_error, "o-", color=COLORS[0], label="median |Δω|, learned")
    if bound_median is not None:
        axis.plot(sigmas_m, bound_median, "k--", lw=1.5, label="efficient estimator: 0.674 × Cramér–Rao sd (median over trials)")
    _against_noise(axis, "median |Δω| (rad/s)")
    axis.set_title(title, fontsize=10)
    return _png(figure)


def top_down(trajectories: dict[str, np.ndarray], zones: dict[str, tuple[np.ndarray, float, np.ndarray, str]],
             goals: dict[str, np.ndarray], title: str) -> bytes:
    """Planar trajectories from above (x radial to the right, y along-track up), starts as dots and goals
    as crosses; each obstacle's keep-out circle at its closest approach, with the ego's position at that
    same step (a small diamond), since the zone constrains same-time positions only."""
    figure, axis = plt.subplots(figsize=(6.8, 6.8))
    colors = {robot: COLORS[index % len(COLORS)] for index, robot in enumerate(trajectories)}
    for robot, path in trajectories.items():
        axis.plot(path[:, 0], path[:, 1], "-", color=colors[robot], lw=1.8, label=robot)
        axis.plot(path[0, 0], path[0, 1], "o", color=colors[robot], ms=6)
        axis.plot(*goals[robot][:2], "x", color=colors[robot], ms=8, mew=2)
    for robot, (centre, radius, ego_position, label) in zones.items():
        axis.add_patch(plt.Circle((float(centre[0]), float(centre[1])), radius, fill=False, ls="--", lw=1, color=colors[robot]))
        axis.plot(*centre[:2], "s", color=colors[robot], ms=4)
        axis.plot(*ego_position[:2], "D", color="k", ms=4)
        axis.annotate(f"ρ around {robot}; {label}", (float(centre[0]), float(centre[1])), xytext=(0, 8), textcoords="offset points",
                      fontsize=7, color="0.25", ha="center")
    axis.set_aspect("equal")
    axis.set_xlabel("x, radial (m)")
    axis.set_ylabel("y, along-track (m)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                title="o start, x goal\n-- zone at closest\napproach, ◆ ego then", title_fontsize=7)
    axis.set_title(title, fontsize=10)
    return _png(figure)


def three_d(trajectories: dict[str, np.ndarray], goals: dict[str, np.ndarray], title: str) -> bytes:
    """Trajectories in 3D (x radial, y along-track, z cross-track), with their ground tracks on z's floor."""
    figure = plt.figure(figsize=(7, 6))
    axis = figure.add_subplot(projection="3d")
    floor = min(float(np.min(p[:, 2])) for p in trajectories.values())
    for index, (robot, path) in enumerate(trajectories.items()):
        color = COLORS[index % len(COLORS)]
        axis.plot(path[:, 0], path[:, 1], path[:, 2], "-", color=color, lw=2, label=robot)
        axis.plot(path[:, 0], path[:, 1], np.full(len(path), floor), ":", color=color, lw=1, alpha=0.6)
        axis.scatter(*path[0], color=color, s=25)
        axis.scatter(*goals[robot], color=color, marker="x", s=40)
    axis.set_xlabel("x, radial (m)")
    axis.set_ylabel("y, along-track (m)")
    axis.set_zlabel("z, cross-track (m)")
    axis.legend(fontsize=8, title="o start, x goal; dotted: ground track", title_fontsize=7)
    axis.set_title(title, fontsize=10)
    return _png(figure)
