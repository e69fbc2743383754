"""The run's figures (thesis Fig. 5-12 to 5-20 and their Ch. 6-7 twins) drawn from plain
data: NumPy arrays, numbers and strings (`outputs.figure_data` gathers them from a run).

This module imports only NumPy and Matplotlib, never JAX or the rest of jaxflow, so that
other processes can draw the figures on the other cores (`Workers`): run as a script
(`python -P _drawing.py NAME...`), it reads one pickled `(data, folder)` from its
standard input, writes the figures NAME... into the folder and prints their file names,
one per line."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

DPI = 110


def subplots(*grid, figsize, **kw):
    """A figure and its axes (`Figure.subplots`' keywords), without pyplot: nothing global
    (backend, open figures) is touched, so the library is safe to call from a notebook or
    a GUI."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kw)


def _two_series(d, keys, ylabels, title=""):
    """Two per-saved-time series side by side, one line per run."""
    fig, ax = subplots(1, 2, figsize=(10, 3.8))
    for s in d["runs"]:
        for a, key in zip(ax, keys):
            a.plot(s["t_s"], s[key], label=s["label"])
    for a, ylabel in zip(ax, ylabels):
        a.set(xlabel="t (s)", ylabel=ylabel)
        a.legend()
    if title:
        ax[0].set_title(title)
    return fig


def _velocity_runout(d):
    """Front speed and runout per saved time (Fig. 5-12, 5-20)."""
    return _two_series(d, ("front_speed_mps", "runout_m"),
                       ("front velocity (m/s)", "runout (m)"), d["title"])


def _volume(d):
    """Total and entrained volume per saved time (Fig. 5-13)."""
    fig, ax = subplots(figsize=(5.5, 3.8))
    for s in d["runs"]:
        ax.plot(s["t_s"], s["total_volume_m3"], label=f"total ({s['label']})")
        ax.plot(s["t_s"], s["entrained_volume_m3"], "--", label=f"entrained ({s['label']})")
    ax.set(xlabel="t (s)", ylabel="volume (m³)", title="volume")
    ax.legend()
    return fig


def _height_rate(d):
    """The largest flow height and entrainment rate per saved time (Fig. 5-15, 5-16)."""
    return _two_series(d, ("max_flow_height_m", "max_entrainment_rate_mps"),
                       ("max flow height (m)", "max entrainment rate (m/s)"))


def _slice_rate(d):
    """The entrainment rate under each slice at a few saved times (Fig. 5-14)."""
    fig, ax = subplots(figsize=(6, 3.8))
    for snap in d["snapshots"]:
        ax.step(snap["x_mid_m"], snap["rate_mps"], where="mid", label=f"t = {snap['t_s']:.0f} s")
    ax.set(xlabel="x (m)", ylabel="entrainment rate (m/s)", title="per-slice entrainment rate")
    ax.legend()
    return fig


def _profiles(d):
    """Debris and bed at a few saved times above, the final deposit and erosion depths
    below (at true scale a deposit of metres on hundreds of metres of relief is
    invisible)."""
    fig, (ax, depth) = subplots(2, 1, figsize=(9, 6))
    xc = d["x_cells_m"]
    depth.fill_between(xc, 0, d["deposit_m"], color="tab:brown",
                       alpha=0.6, step="mid", label="final deposit (slope-normal)")
    depth.fill_between(xc, 0, -d["erosion_m"], color="tab:red", alpha=0.6,
                       step="mid", label="erosion (vertical)")
    depth.axhline(0, color="k", lw=0.6)
    depth.set(xlabel="x (m)", ylabel="depth (m)")
    depth.legend(fontsize=7)
    ax.plot(xc, d["z_initial_m"], "k-", lw=0.8, label="initial bed")
    ax.plot(xc, d["z_rigid_m"], "k:", lw=0.8, label="rigid bed")
    for snap in d["snapshots"]:
        zb = snap["z_bed_m"]
        ax.fill_between(snap["x_mid_m"], zb, zb + snap["height_m"], alpha=0.5,
                        label=f"t = {snap['t_s']:.0f} s")
    ax.set(xlabel="x (m)", ylabel="z (m)", title=f"debris and bed{d['recon']}")
    ax.legend(fontsize=7)
    return fig


def _erosion(d):
    """The final erosion depth along the channel, with the observed stations."""
    fig, ax = subplots(figsize=(7, 3.5))
    ax.plot(d["x_cells_m"], d["erosion_m"])
    for st in d["erosion_stations"]:
        ax.errorbar(st["x_m"], st["value"], yerr=st["sd"], fmt="ro")
    ax.set(xlabel="x (m)", ylabel="erosion depth (m)", title="erosion depth along the channel")
    return fig


def _observed(d):
    """Each observation's simulated value over its observed one, with its sd (a summary's
    "observations")."""
    rows = d["observations"]
    fig, ax = subplots(figsize=(6, max(2.5, 0.5 * len(rows) + 1)))
    if rows:
        names = list(rows)
        rel = [rows[n]["simulated"] / rows[n]["observed"] for n in names]
        err = [rows[n]["sd"] / rows[n]["observed"] for n in names]
        ax.errorbar(np.ones(len(names)), range(len(names)), xerr=err, fmt="ks",
                    label="observed ± sd")
        ax.plot(rel, range(len(names)), "ro", label="simulated")
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.axvline(1, color="0.7")
        ax.legend(fontsize=8)
    ax.set(xlabel="value / observed", title="simulated vs observed")
    return fig


FIGURES = {"velocity_runout.png": _velocity_runout, "volume.png": _volume,
           "height_rate.png": _height_rate, "slice_rate.png": _slice_rate,
           "profiles.png": _profiles, "erosion.png": _erosion, "observed.png": _observed}


def draw(data: dict, folder: Path, names=None) -> list[str]:
    """Write the figures `names` (default all of FIGURES, in its order) into `folder`;
    returns their file names."""
    names = list(FIGURES) if names is None else list(names)
    for name in names:
        fig = FIGURES[name](data)
        fig.tight_layout()
        fig.savefig(Path(folder) / name, dpi=DPI)
    return names


def _runs(names: list, n: int) -> list[list]:
    """`names` cut into `n` contiguous runs, the longer ones last (FIGURES' first ones take
    the longest to draw)."""
    q, r = divmod(len(names), n)
    ends = np.cumsum([q + (i >= n - r) for i in range(n)])
    return [names[a:b] for a, b in zip([0, *ends[:-1]], ends)]


class Workers:
    """Up to `n` processes that draw the figures `names` (default all of FIGURES) beside
    this one, each a contiguous run of them. Each runs this file as a script: started
    before the caller computes what to draw, it imports Matplotlib and draws a tiny figure
    meanwhile (`warm_up`); `send` then gives it the data, and `finish` waits for the
    files. What a worker fails to draw is drawn here. Use as a context manager: leaving
    it ends the workers."""

    def __init__(self, n: int, names=None):
        self.names = list(FIGURES) if names is None else list(names)
        self._jobs, self._threads = [], []
        if not sys.executable:  # an embedded interpreter: no Python to start
            n = 0
        for part in _runs(self.names, min(n, len(self.names))) if n > 0 else []:
            try:
                proc = subprocess.Popen([sys.executable, "-P", str(Path(__file__).resolve()),
                                         *part], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            except OSError:  # no process to be had: these figures are drawn here
                break
            self._jobs.append((proc, part))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self) -> None:
        """End the workers still running; a worker asked to draw (`send`) is reaped by
        its own thread."""
        for proc, _ in self._jobs:
            if proc.poll() is None:
                proc.kill()
        for t in self._threads:
            t.join()
        if not self._threads:
            for proc, _ in self._jobs:
                proc.communicate()
        self._jobs, self._threads = [], []

    def send(self, data: dict, folder: Path) -> None:
        """Start drawing `draw(data, folder, self.names)` in the workers; `finish` waits."""
        self._drawn: set[str] = set()

        def ask(proc, part):
            try:
                out, _ = proc.communicate(pickle.dumps((data, str(folder))))
            except OSError:  # the worker died before reading: its figures are drawn here
                return
            if proc.returncode == 0:
                self._drawn.update(set(out.decode().split()) & set(part))

        self._threads = [threading.Thread(target=ask, args=job) for job in self._jobs]
        for t in self._threads:
            t.start()
        self._sent = data, folder

    def finish(self) -> list[str]:
        """Wait for the figures `send` asked for, draw here what no worker drew, and
        return their file names."""
        for t in self._threads:
            t.join()
        self._jobs, self._threads = [], []
        data, folder = self._sent
        draw(data, folder, [n for n in self.names if n not in self._drawn])
        return self.names


def warm_up() -> None:
    """Load what a first figure costs (Matplotlib's font, glyphs, layout and PNG writer) by
    drawing a tiny one: a worker does this while it waits for its data. (Drawing every
    figure on small data takes more CPU and does not make the real drawing faster:
    docs/benchmarks.md, "No warm-up".)"""
    import io

    fig, ax = subplots(figsize=(2, 2))
    ax.plot([0.0, 1.0], [0.0, 1.0], label="a")
    ax.set(xlabel="x (m)", ylabel="v (m/s)", title="t = 1 s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(io.BytesIO(), dpi=10)


def _serve(names: list[str]) -> None:
    warm_up()
    data, folder = pickle.load(sys.stdin.buffer)
    for name in draw(data, Path(folder), names):
        print(name)
    sys.stdout.flush()
    # Every file is written: end without the interpreter's teardown of Matplotlib's
    # modules (~0.06 s), which the caller would wait for.
    os._exit(0)


if __name__ == "__main__":
    _serve(sys.argv[1:])
