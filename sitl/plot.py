"""``sitl plot LOG``: PNG figures of a truth log (a log directory or its truth.csv), matplotlib Agg.

Figures: trajectory.png (top view and height over time), attitude.png (roll, pitch, yaw), rotors.png
(speed and DC current per rotor, phase currents when logged), battery.png (voltage, current, SOC),
tilt.png (servo angles; only for airframes with servos), wind.png (wind at the vehicle).
Parameter changes recorded in run.json are drawn as vertical lines on the time plots.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .truth_log import CSV_NAME, RUN_NAME, read_csv


def _resolve(log) -> tuple[Path, Path]:
    p = Path(log)
    csv_path = p / CSV_NAME if p.is_dir() else p
    if not csv_path.is_file():
        raise FileNotFoundError(f"{log}: no {CSV_NAME} there (expected a log directory or a truth.csv)")
    return csv_path, csv_path.parent


def _events(directory: Path) -> list[dict]:
    run = directory / RUN_NAME
    if not run.is_file():
        return []
    try:
        return json.loads(run.read_text()).get("events", [])
    except (OSError, ValueError):
        return []


def _mark(axes, events) -> None:
    for ax in axes:
        for e in events:
            ax.axvline(e["time_s"], color="0.6", lw=0.8, ls="--")
    labels: dict[float, list[str]] = {}
    for e in events:                           # one label per instant
        labels.setdefault(round(e["time_s"], 3), []).append(f"{e['name']}={e['value']:g}")
    for t, texts in labels.items():
        axes[0].annotate(", ".join(texts), (t, 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top",
                         ha="right", fontsize=7, color="0.35")


def _columns(d: dict, prefix: str, suffix: str) -> list[tuple[int, np.ndarray]]:
    out = []
    k = 1
    while f"{prefix}{k}{suffix}" in d:
        out.append((k, d[f"{prefix}{k}{suffix}"]))
        k += 1
    return out


def plot_log(log, out_dir=None) -> list[Path]:
    """Write the figures; returns their paths. out_dir defaults to the log's directory."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    csv_path, directory = _resolve(log)
    d = read_csv(csv_path)
    if len(d["time_s"]) == 0:
        raise ValueError(f"{csv_path}: the log has no rows")
    out = Path(out_dir) if out_dir else directory
    out.mkdir(parents=True, exist_ok=True)
    t = d["time_s"]
    events = _events(directory)
    written = []

    def save(fig, name):
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    fig, (top, height) = plt.subplots(1, 2, figsize=(11, 4.5))
    top.plot(d["east_m"], d["north_m"], lw=1.2)
    top.plot(d["east_m"][:1], d["north_m"][:1], "go", label="start")
    top.plot(d["east_m"][-1:], d["north_m"][-1:], "rs", label="end")
    top.set(xlabel="east (m)", ylabel="north (m)", title="trajectory, top view")
    top.axis("equal")
    top.legend(fontsize=8)
    height.plot(t, -d["down_m"], lw=1.2)
    height.set(xlabel="sim time (s)", ylabel="height above origin (m)", title="height")
    _mark([height], events)
    save(fig, "trajectory.png")

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for ax, name in zip(axes, ("roll", "pitch", "yaw")):
        ax.plot(t, d[f"{name}_deg"], lw=1.0)
        ax.set_ylabel(f"{name} (deg)")
    axes[0].set_title("attitude (truth)")
    axes[-1].set_xlabel("sim time (s)")
    _mark(axes, events)
    save(fig, "attitude.png")

    phases = _columns(d, "rotor", "_phase_a_a")
    fig, axes = plt.subplots(3 if phases else 2, 1, figsize=(10, 8 if phases else 6), sharex=True)
    for k, rpm in _columns(d, "rotor", "_rpm"):
        axes[0].plot(t, rpm, lw=1.0, label=f"rotor {k}")
        axes[1].plot(t, d[f"rotor{k}_dc_a"], lw=1.0, label=f"rotor {k}")
    axes[0].set(ylabel="speed (rpm)", title="rotors")
    axes[1].set_ylabel("ESC DC current (A)")
    axes[0].legend(fontsize=8, ncol=3)
    if phases:
        for letter in "abc":
            axes[2].plot(t, d[f"rotor1_phase_{letter}_a"], lw=0.6, label=f"phase {letter}")
        axes[2].set_ylabel("rotor 1 phase currents (A)")
        axes[2].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("sim time (s)")
    _mark(axes, events)
    save(fig, "rotors.png")

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    axes[0].plot(t, d["battery_v"], lw=1.0)
    axes[0].set(ylabel="voltage (V)", title="battery")
    axes[1].plot(t, d["battery_a"], lw=1.0)
    axes[1].set_ylabel("current (A)")
    axes[2].plot(t, 100.0 * d["battery_soc"], lw=1.0)
    axes[2].set(ylabel="SOC (%)", xlabel="sim time (s)")
    _mark(axes, events)
    save(fig, "battery.png")

    servos = _columns(d, "servo", "_deg")
    if servos:
        fig, ax = plt.subplots(figsize=(10, 3.5))
        for k, angle in servos:
            ax.plot(t, angle, lw=1.0, label=f"servo {k}")
        ax.set(xlabel="sim time (s)", ylabel="angle (deg)", title="tail tilt (servo angles)")
        ax.legend(fontsize=8)
        _mark([ax], events)
        save(fig, "tilt.png")

    fig, ax = plt.subplots(figsize=(10, 3.5))
    for c in ("n", "e", "d"):
        ax.plot(t, d[f"wind_{c}_m_s"], lw=0.8, label=f"wind {c.upper()}")
    ax.set(xlabel="sim time (s)", ylabel="wind (m/s)", title="wind at the vehicle (NED)")
    ax.legend(fontsize=8)
    _mark([ax], events)
    save(fig, "wind.png")
    return written
