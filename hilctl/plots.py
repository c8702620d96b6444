"""PNG figures of a run (`hilctl report`) and of several runs overlaid (`hilctl compare`), after the
paper's Figures 2–6: tracking, torque, error, error bars after the transient, disturbance estimate.

Pure functions: data and an output directory in, the list of written paths out; nothing printed.
Rendered with matplotlib's Agg canvas on `Figure` objects (no pyplot, no global backend state).
Long logs are drawn through a min/max envelope (`decimate`), so spikes and chattering stay visible
while a 600,000-cycle run is drawn in a few seconds; statistics always use every sample.

A figure whose data the log lacks is not written (disturbance.png needs `d_true`; a log with no
cycles gives no figures), so callers should use the returned list rather than assume the names.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from hilctl.log_reader import LogData

FIGSIZE = (12.0, 7.0)  # inches
DPI = 150
# A line with more samples than this is drawn as its min/max envelope of (MAX_POINTS - 2) // 2 buckets:
# ≥ 5 buckets per pixel column of a 12 in × 150 dpi figure's 3-column subplot (~480 px), so it looks
# the same as the full line. 20,000 looked no different and took ~1 s longer per 600k-cycle report.
MAX_POINTS = 5_000
PNG_COMPRESS_LEVEL = 3  # zlib level: 6 (PIL's default) costs ~0.1 s more per chattering figure, saves ~7 %
ERROR_REFERENCES = ("q_true", "q_meas")

REF_COLOR, TRUTH_COLOR, LIMIT_COLOR = "black", "black", "tab:red"
RUN_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
              "tab:gray", "tab:olive", "tab:cyan")
LIMIT_IN_VIEW = 2.0  # the torque limit is drawn in view when it is within this factor of the data's peak


# --- decimation -------------------------------------------------------------------------------


def decimate(t, y, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) with at most max_points points for display. Unchanged if len(y) <= max_points; else the
    first and the last point and, for each bucket, its minimum and its maximum in time order: the
    samples in between are cut into consecutive buckets of ceil((N − 2) / B) samples (the last may
    be shorter), B = (max_points − 2) // 2. NaNs are skipped within a bucket; a bucket of NaNs gives
    a NaN, so the line shows the gap."""
    t, y = np.asarray(t), np.asarray(y)
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(f"decimate needs 1-D t and y of the same length, got {t.shape} and {y.shape}")
    if max_points < 4:
        raise ValueError(f"decimate needs max_points >= 4, got {max_points}")
    n = len(y)
    if n <= max_points:
        return t, y
    n_buckets = (max_points - 2) // 2
    inner = y[1:-1].astype(np.float64, copy=False)
    size = -(-len(inner) // n_buckets)  # ceil: every bucket holds at least one real sample
    n_buckets = -(-len(inner) // size)
    pad = n_buckets * size - len(inner)
    nan = np.isnan(inner)
    lo = np.concatenate([np.where(nan, np.inf, inner), np.full(pad, np.inf)]).reshape(n_buckets, size)
    hi = np.concatenate([np.where(nan, -np.inf, inner), np.full(pad, -np.inf)]).reshape(n_buckets, size)
    start = np.arange(n_buckets) * size
    i_min, i_max = start + lo.argmin(axis=1), start + hi.argmax(axis=1)
    pairs = np.stack([np.minimum(i_min, i_max), np.maximum(i_min, i_max)], axis=1).ravel()
    idx = np.concatenate([[0], np.minimum(pairs, len(inner) - 1) + 1, [n - 1]])
    return t[idx], y[idx]


# --- data -------------------------------------------------------------------------------------


class _Run:
    """What the figures need of one log, as (N, n) float arrays; None for what the log lacks."""

    def __init__(self, label: str, log: LogData, error_reference: str):
        if error_reference not in ERROR_REFERENCES:
            raise ValueError(f"error_reference must be one of {ERROR_REFERENCES}, got {error_reference!r}")
        self.label, self.log, self.meta = label, log, log.metadata or {}
        self.t = np.asarray(log.t, dtype=np.float64).ravel()
        self.n_cycles = len(self.t)
        f = {name: self._field(log, name) for name in ("q_des", "q_meas", "q_true", "tau_ctrl",
                                                       "tau_applied", "d_hat", "d_true")}
        self.n_joints = max((a.shape[1] for a in f.values() if a is not None), default=0)
        self.q_des, self.q_ref = f["q_des"], f[error_reference]
        if self.q_ref is None and error_reference == "q_true" and f["q_meas"] is not None:
            raise ValueError(f"{label}: the log has no q_true (not a simulation); use error_reference='q_meas'")
        self.e = None if self.q_des is None or self.q_ref is None else self._minus(self.q_des, self.q_ref)
        self.tau_applied, self.tau_ctrl = f["tau_applied"], f["tau_ctrl"]
        self.d_hat, self.d_true = f["d_hat"], f["d_true"]
        finite = None if self.d_hat is None else self.d_hat[np.isfinite(self.d_hat)]
        self.has_observer = finite is not None and bool(np.any(finite != 0))
        self.ref_label = "true" if error_reference == "q_true" else "measured"
        self.names = [n.strip() for n in self.meta.get("joint_names", "").split(",") if n.strip()]
        self.torque_limit = self._floats(self.meta.get("torque_limit", ""))

    def _field(self, log: LogData, name: str) -> np.ndarray | None:
        a = (log.fields or {}).get(name)
        if a is None:
            return None
        a = np.asarray(a, dtype=np.float64)
        a = a.reshape(len(a), -1) if a.ndim != 2 else a
        return a if len(a) == self.n_cycles else None  # a field that does not match t is unusable

    @staticmethod
    def _minus(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        n = min(a.shape[1], b.shape[1])
        return a[:, :n] - b[:, :n]

    @staticmethod
    def _floats(text: str) -> list[float]:
        try:
            return [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            return []

    def title(self) -> str:
        controller, observer = self.meta.get("controller"), self.meta.get("observer")
        name = controller or self.label
        if observer:
            name += f" (observer {observer})"
        profile = self.meta.get("profile_name")
        if profile:
            name += f" · profile {profile}"
        if self.log.complete is False:
            name += " · log cut short"
        return name

    def column(self, a: np.ndarray | None, j: int) -> np.ndarray | None:
        return None if a is None or j >= a.shape[1] else a[:, j]

    def abs_error_after(self, transient_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Per joint mean and std of |e| [rad] over finite samples with t ≥ transient_s (NaN if none)."""
        n = self.n_joints
        mean, std = np.full(n, np.nan), np.full(n, np.nan)
        if self.e is None:
            return mean, std
        after = np.abs(self.e[self.t >= transient_s])
        for j in range(after.shape[1]):
            x = after[:, j][np.isfinite(after[:, j])]
            if len(x):
                mean[j], std[j] = x.mean(), x.std()
        return mean, std


def _joint_names(runs: Sequence[_Run], n: int) -> list[str]:
    names = next((r.names for r in runs if r.names), [])
    return [f"{j + 1} {names[j].removesuffix('_joint')}" if j < len(names) else f"joint {j + 1}"
            for j in range(n)]


def _torque_limit(runs: Sequence[_Run], j: int) -> float | None:
    for r in runs:
        if j < len(r.torque_limit) and math.isfinite(r.torque_limit[j]) and r.torque_limit[j] > 0:
            return r.torque_limit[j]
    return None


# --- drawing ----------------------------------------------------------------------------------


def _grid(n: int) -> tuple[int, int]:
    rows = 1 if n <= 3 else 2 if n <= 8 else math.ceil(n / 4)
    return rows, math.ceil(n / rows)


def _figure(title: str) -> Figure:
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title, fontsize=13)
    return fig


def _joint_axes(fig: Figure, n: int, names: list[str], ylabel: str) -> list[Axes]:
    rows, cols = _grid(n)
    grid = fig.subplots(rows, cols, sharex=True, squeeze=False)
    axes = list(grid.ravel())
    for ax in axes[n:]:
        ax.remove()
    for j, ax in enumerate(axes[:n]):
        ax.set_title(names[j], fontsize=11)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3, linewidth=0.6)
        if j + cols >= n:  # nothing below it: it carries the time axis
            ax.set_xlabel("t [s]")
            ax.xaxis.set_tick_params(labelbottom=True)
    return axes[:n]


def _plot(ax: Axes, t: np.ndarray, y: np.ndarray | None, **style) -> bool:
    if y is None:
        return False
    td, yd = decimate(t, y)
    if len(td) < 2:
        style.setdefault("marker", "o")
        style.setdefault("markersize", 3)
    ax.plot(td, yd, **style)
    return True


def _legend(fig: Figure, handles: list) -> None:
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 6), frameon=False,
                   fontsize=10)


def _line(label: str, **style) -> Line2D:
    return Line2D([], [], label=label, **style)


def _save(fig: Figure, out_dir: Path, name: str) -> Path:
    path = out_dir / name
    fig.savefig(path, dpi=DPI, format="png", pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return path


def _peak(values: list[np.ndarray]) -> float:
    peaks = [np.nanmax(np.abs(v)) for v in values if v is not None and np.any(np.isfinite(v))]
    return max(peaks, default=0.0)


def _draw_limit(ax: Axes, limit: float | None, peak: float) -> bool:
    """Dashed ±limit lines; in view only when the data come near it, else noted in the subplot title."""
    if limit is None:
        return False
    if peak == 0 or limit <= LIMIT_IN_VIEW * peak:
        for sign in (1, -1):
            ax.axhline(sign * limit, color=LIMIT_COLOR, linestyle="--", linewidth=1.0)
        return True
    ax.set_title(f"{ax.get_title()} · limit ±{limit:g} N·m off scale", fontsize=10)  # in the title: never on the data
    return False


# --- the five figures, for one run or several -------------------------------------------------


def _tracking(runs: list[_Run], out_dir: Path, title: str, n: int, names: list[str]) -> Path | None:
    if not any(r.q_ref is not None for r in runs):
        return None
    fig = _figure(f"Joint positions $q_d$ and $q$ — {title}")
    axes = _joint_axes(fig, n, names, "q [rad]")
    ref = next((r for r in runs if r.q_des is not None), None)
    handles = []
    for i, r in enumerate(runs):
        color = RUN_COLORS[i % len(RUN_COLORS)]
        label = f"$q$ ({r.ref_label})" if len(runs) == 1 else f"{r.label}: $q$ ({r.ref_label})"
        if any([_plot(ax, r.t, r.column(r.q_ref, j), color=color, linewidth=1.2) for j, ax in enumerate(axes)]):
            handles.append(_line(label, color=color, linewidth=1.2))
    if ref is not None:
        for j, ax in enumerate(axes):
            _plot(ax, ref.t, ref.column(ref.q_des, j), color=REF_COLOR, linestyle="--", linewidth=1.0)
        handles.insert(0, _line("$q_d$ (reference)", color=REF_COLOR, linestyle="--", linewidth=1.0))
    _legend(fig, handles)
    return _save(fig, out_dir, "tracking.png")


def _error(runs: list[_Run], out_dir: Path, title: str, n: int, names: list[str], transient_s: float) -> Path | None:
    if not any(r.e is not None for r in runs):
        return None
    reference = runs[0].ref_label
    fig = _figure(f"Tracking error $e = q_d - q$ ({reference} $q$) — {title}")
    axes = _joint_axes(fig, n, names, "e [mrad]")
    handles = []
    for i, r in enumerate(runs):
        color = RUN_COLORS[i % len(RUN_COLORS)]
        e = None if r.e is None else r.e * 1e3
        if any([_plot(ax, r.t, r.column(e, j), color=color, linewidth=0.9) for j, ax in enumerate(axes)]):
            handles.append(_line(r.label if len(runs) > 1 else f"e ({reference} q)", color=color, linewidth=1.2))
    t_end = max((float(np.nanmax(r.t)) for r in runs if r.n_cycles and np.any(np.isfinite(r.t))), default=0.0)
    if 0 < transient_s <= t_end:
        for ax in axes:
            ax.axvline(transient_s, color="0.4", linestyle=":", linewidth=1.0)
        handles.append(_line(f"end of transient, t = {transient_s:g} s", color="0.4", linestyle=":"))
    _legend(fig, handles)
    return _save(fig, out_dir, "error.png")


def _torque(runs: list[_Run], out_dir: Path, title: str, n: int, names: list[str]) -> Path | None:
    if not any(r.tau_applied is not None for r in runs):
        return None
    fig = _figure(rf"Joint torques $\tau$ — {title}")
    axes = _joint_axes(fig, n, names, "τ [N·m]")
    handles, shown_ctrl, shown_limit = [], False, False
    for i, r in enumerate(runs):
        color = RUN_COLORS[i % len(RUN_COLORS)]
        label = r"$\tau$ applied" if len(runs) == 1 else r.label
        drawn = False
        for j, ax in enumerate(axes):
            applied, ctrl = r.column(r.tau_applied, j), r.column(r.tau_ctrl, j)
            if len(runs) == 1 and ctrl is not None and applied is not None and _differs(ctrl, applied):
                _plot(ax, r.t, ctrl, color=color, alpha=0.3, linewidth=0.8)
                shown_ctrl = True
            drawn |= _plot(ax, r.t, applied, color=color, linewidth=0.9)
        if drawn:
            handles.append(_line(label, color=color, linewidth=1.2))
    if shown_ctrl:
        handles.append(_line(r"$\tau$ controller (before safety shaping)", color=RUN_COLORS[0], alpha=0.3))
    for j, ax in enumerate(axes):
        peak = _peak([r.column(a, j) for r in runs for a in (r.tau_applied, r.tau_ctrl if shown_ctrl else None)])
        shown_limit |= _draw_limit(ax, _torque_limit(runs, j), peak)
    if shown_limit:
        handles.append(_line("torque limit", color=LIMIT_COLOR, linestyle="--"))
    _legend(fig, handles)
    return _save(fig, out_dir, "torque.png")


def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    both = np.isfinite(a) & np.isfinite(b)
    return bool(np.any(np.isfinite(a) != np.isfinite(b)) or np.any(np.abs(a[both] - b[both]) > 1e-9))


def _disturbance(runs: list[_Run], out_dir: Path, title: str, n: int, names: list[str]) -> Path | None:
    truth = next((r for r in runs if r.d_true is not None and r.has_observer),
                 next((r for r in runs if r.d_true is not None), None))
    if truth is None:
        return None
    estimators = [(i, r) for i, r in enumerate(runs) if r.has_observer and r.d_hat is not None]
    what = "estimate $\\hat d$ and true $d$" if estimators else "true $d$ (no observer, so no estimate)"
    fig = _figure(f"Lumped disturbance: {what} — {title}")
    axes = _joint_axes(fig, n, names, "d [N·m]")
    handles = []
    for j, ax in enumerate(axes):
        _plot(ax, truth.t, truth.column(truth.d_true, j), color=TRUTH_COLOR, linewidth=1.0, zorder=3)
    truth_label = "$d$ true" if len(runs) == 1 else f"$d$ true ({truth.label})"
    handles.append(_line(truth_label, color=TRUTH_COLOR, linewidth=1.0))
    for i, r in estimators:
        color = RUN_COLORS[i % len(RUN_COLORS)]
        for j, ax in enumerate(axes):
            _plot(ax, r.t, r.column(r.d_hat, j), color=color, linewidth=1.0, alpha=0.9)
        handles.append(_line(r"$\hat d$" + (f" {r.label}" if len(runs) > 1 else ""), color=color, linewidth=1.2))
    _legend(fig, handles)
    return _save(fig, out_dir, "disturbance.png")


def _error_bars(runs: list[_Run], out_dir: Path, title: str, n: int, names: list[str],
                transient_s: float) -> Path | None:
    stats = [tuple(x * 1e3 for x in r.abs_error_after(transient_s)) for r in runs]
    if not any(np.any(np.isfinite(mean)) for mean, _ in stats):
        return None
    reference = runs[0].ref_label
    fig = _figure(f"Mean tracking error after the transient (t ≥ {transient_s:g} s) — {title}")
    ax = fig.subplots()
    width = 0.8 / len(runs)
    x = np.arange(n)
    top = 0.0
    for i, (r, (mean, std)) in enumerate(zip(runs, stats, strict=True)):
        mean, std = np.pad(mean, (0, n - len(mean)), constant_values=np.nan), np.pad(
            std, (0, n - len(std)), constant_values=np.nan)
        ok = np.isfinite(mean)
        if not ok.any():
            continue
        xs = x[ok] - 0.4 + width * (i + 0.5)
        ax.bar(xs, mean[ok], width * 0.9, yerr=std[ok], capsize=3, color=RUN_COLORS[i % len(RUN_COLORS)],
               label=r.label, error_kw={"elinewidth": 1.0, "ecolor": "0.2"})
        tips = mean[ok] + np.nan_to_num(std[ok])
        for xi, yi, m in zip(xs, tips, mean[ok], strict=True):
            ax.annotate(f"{m:.3g}", (xi, yi), xytext=(0, 3), textcoords="offset points", ha="center", va="bottom",
                        fontsize=8 if len(runs) < 4 else 6)
        top = max(top, float(np.max(tips)))
    ax.set_xticks(x, names)
    ax.set_xlim(-0.6, n - 0.4)
    if top > 0:
        ax.set_ylim(0, top * 1.12)
    ax.set_xlabel("joint")
    ax.set_ylabel(f"mean |e| [mrad], e = $q_d - q$ ({reference} $q$)")
    ax.set_title("bar: mean |e|; whisker: ± std of |e|", fontsize=10)
    ax.grid(True, axis="y", alpha=0.3, linewidth=0.6)
    if len(runs) > 1:
        ax.legend(loc="upper left", frameon=False)
    return _save(fig, out_dir, "error_bars.png")


def _figures(runs: list[_Run], out_dir: Path, title: str, transient_s: float) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [r for r in runs if r.n_cycles > 0 and r.n_joints > 0]
    if not runs:
        return []
    n = max(r.n_joints for r in runs)
    names = _joint_names(runs, n)
    written = [
        _tracking(runs, out_dir, title, n, names),
        _error(runs, out_dir, title, n, names, transient_s),
        _torque(runs, out_dir, title, n, names),
        _disturbance(runs, out_dir, title, n, names),
        _error_bars(runs, out_dir, title, n, names, transient_s),
    ]
    return [p for p in written if p is not None]


def _default_transient(log: LogData) -> float:
    try:
        value = float((log.metadata or {}).get("transient_s", "0"))
    except ValueError:
        return 0.0
    return value if math.isfinite(value) else 0.0


def report_figures(log: LogData, out_dir: Path, error_reference: str,
                   transient_s: float | None = None) -> list[Path]:
    """One run's figures in out_dir (created if needed): tracking.png, error.png, torque.png,
    disturbance.png (only if the log has d_true) and error_bars.png (mean and std of |e| over
    t ≥ transient_s; default: the log's metadata "transient_s", else 0). error_reference is
    "q_true" or "q_meas": the position q that e = q_d − q is computed against. Returns the paths
    written, in that order; a log with no cycles gives none."""
    label = (log.metadata or {}).get("controller") or (Path(log.path).stem if log.path else "run")
    run = _Run(label, log, error_reference)
    transient = _default_transient(log) if transient_s is None else float(transient_s)
    return _figures([run], out_dir, run.title(), transient)


def compare_figures(runs: list[tuple[str, LogData]], out_dir: Path, error_reference: str,
                    transient_s: float) -> list[Path]:
    """The same five figures with the runs overlaid, one colour and legend entry per (label, log):
    q_d once (from the first run) then each run's q; e; τ applied; d̂ of each run with an observer
    (d_hat not all zero) against d_true of one run; mean |e| after transient_s grouped per joint."""
    data = [_Run(label, log, error_reference) for label, log in runs]
    title = "comparison: " + ", ".join(label for label, _ in runs) if runs else "comparison"
    return _figures(data, out_dir, title, float(transient_s))


def torque_prediction_figure(t: np.ndarray, measured: np.ndarray, predictions: dict[str, np.ndarray],
                             names: list[str], path: Path, title: str) -> Path:
    """`hilctl identify`'s validation: measured torque per joint against each model's prediction."""
    n = measured.shape[1]
    fig = _figure(title)
    axes = _joint_axes(fig, n, names, "τ [N·m]")
    dashes = ("-", "--", ":", "-.")
    styles = [dict(color=c, linewidth=1.0, linestyle=ls) for c, ls in zip(RUN_COLORS, dashes, strict=False)]
    for j, ax in enumerate(axes):
        _plot(ax, t, measured[:, j], color=REF_COLOR, linewidth=1.6)
        for style, predicted in zip(styles, predictions.values(), strict=False):
            _plot(ax, t, predicted[:, j], **style)
    _legend(fig, [_line("measured", color=REF_COLOR, linewidth=1.6)]
            + [_line(label, **style) for style, label in zip(styles, predictions, strict=False)])
    return _save(fig, path.parent, path.name)
