"""Robustness envelopes of a Monte Carlo sweep (plant.uncertainty drawn per seed, hilctl.uncertainty):
for each strategy at each set of swept values, over its draws, the median, the 5th–95th percentile and
the worst case of each metric, and a figure of them. `hilctl report SWEEP_DIR` shows them when the
sweep drew its model.

A run stopped by a safety fault has no metrics: it is counted (faults), never averaged in; the worst
case over the draws is then "a fault" in the table, not a number.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.table import Table

from hilctl.render import SHOWN
from hilctl.sweep_report import _figure, _file_part, _joint_text, _log_if_wide, _save, summarise
from hilctl.text import shown

ENVELOPE_METRICS = ("mean_abs_e_after", "rms_e_after", "max_abs_e", "rms_tau", "tau_variation_per_s",
                    "rms_d_error_after")
PERCENTILES = (5.0, 50.0, 95.0)


@dataclass
class Envelope:
    controller: str
    params: dict[str, str]
    draws: int  # completed runs
    faults: int
    p5: float
    median: float
    p95: float
    worst: float

    def to_json(self) -> dict:
        def num(x):
            return float(x) if np.isfinite(x) else None
        return {"controller": self.controller, "params": self.params, "draws": self.draws, "faults": self.faults,
                "p5": num(self.p5), "median": num(self.median), "p95": num(self.p95), "worst": num(self.worst)}


def envelopes(folder: Path, joint: str = "mean", metrics=ENVELOPE_METRICS) -> dict[str, list[Envelope]]:
    """metric -> one Envelope per group (strategy × swept values), in the sweep's order."""
    out = {}
    for metric in metrics:
        summary = summarise(folder, metric, joint)
        rows = []
        for g in summary.groups:
            values = g.values[np.isfinite(g.values)]
            p5, median, p95 = np.percentile(values, PERCENTILES) if values.size else (np.nan,) * 3
            rows.append(Envelope(g.controller, dict(g.params), int(values.size), g.faults, float(p5), float(median),
                                 float(p95), float(values.max()) if values.size else np.nan))
        out[metric] = rows
    return out


def envelope_view(env: dict[str, list[Envelope]], joint: str, draws: int) -> Table:
    """One row per strategy (and swept values) and metric: median, 5th and 95th percentile, worst."""
    first = next(iter(env.values()))
    params = list(first[0].params) if first else []
    table = Table(title=f"robustness over {draws} draws of the model · {_joint_text(joint)}", title_justify="left",
                  caption="every metric is lower-is-better; worst: the largest over the draws; faults: runs a "
                          "safety check stopped (no metrics, not in the figures)", caption_justify="left")
    table.add_column("strategy", no_wrap=True)
    for p in params:
        table.add_column(shown(p), justify="right")
    for head in ("metric", "unit", "median", "5 %", "95 %", "worst", "runs", "faults"):
        table.add_column(head, justify="right" if head not in ("metric", "unit") else "left", no_wrap=True)
    for i, group in enumerate(first):
        for j, (metric, rows) in enumerate(env.items()):
            e = rows[i]
            label, scale, unit, decimals = SHOWN[metric]
            numbers = [f"{x * scale:.{decimals}f}" if np.isfinite(x) else "—"
                       for x in (e.median, e.p5, e.p95, e.worst)]
            head = [shown(group.controller), *(shown(group.params[p]) for p in params)] if j == 0 else \
                [""] * (1 + len(params))
            table.add_row(*head, label, unit, *numbers, str(e.draws), str(e.faults) if e.faults else "",
                          end_section=j == len(env) - 1)
    return table


def envelope_figure(env: dict[str, list[Envelope]], joint: str, draws: int, out_dir: Path) -> Path:
    """robustness.png: a panel per metric; per group a bar over the 5th–95th percentile, the median as a
    dot and the worst case as a cross."""
    from hilctl.plots import RUN_COLORS

    fig = _figure(f"robustness over {draws} draws of the model ({_joint_text(joint)}): "
                  "bar 5th–95th percentile, dot median, × worst")
    metrics = list(env)
    cols = 3
    axes = fig.subplots((len(metrics) + cols - 1) // cols, cols, squeeze=False).ravel()
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    for ax, metric in zip(axes, metrics, strict=False):
        label, scale, unit, _ = SHOWN[metric]
        rows = env[metric]
        names = [" ".join([r.controller, *(f"{v}" for v in r.params.values())]) for r in rows]
        controllers = list(dict.fromkeys(r.controller for r in rows))
        for i, r in enumerate(rows):
            color = RUN_COLORS[controllers.index(r.controller) % len(RUN_COLORS)]
            if not r.draws:
                continue
            ax.plot([i, i], [r.p5 * scale, r.p95 * scale], color=color, linewidth=6, alpha=0.45,
                    solid_capstyle="butt")
            ax.plot(i, r.median * scale, "o", color=color)
            ax.plot(i, r.worst * scale, "x", color=color, markersize=8)
        _log_if_wide(ax, np.array([x * scale for r in rows for x in (r.p5, r.worst)]))
        ax.set_xticks(range(len(rows)), names, rotation=20 if len(rows) > 3 else 0, fontsize=8)
        ax.set_title(f"{label} [{unit}]", fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
    path = _save(fig, out_dir, f"robustness-{_file_part(joint)}.png")
    return path
