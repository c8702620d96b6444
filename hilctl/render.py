"""Rich renderables for people: run summaries, reports and comparisons. Builds, never prints
(cli.py prints)."""

from __future__ import annotations

import numpy as np
from rich.console import Group
from rich.table import Table
from rich.text import Text

from hilctl.report import METRICS, OBSERVER_METRICS, Comparison, RunReport
from hilctl.text import plain, shown

# How each metric is shown: (short label, scale, unit, decimals).
SHOWN = {
    "rms_e": ("RMS e", 1e3, "mrad", 3),
    "mean_abs_e": ("mean |e|", 1e3, "mrad", 3),
    "rms_e_after": ("RMS e after", 1e3, "mrad", 3),
    "mean_abs_e_after": ("mean |e| after", 1e3, "mrad", 3),
    "max_abs_e": ("max |e|", 1e3, "mrad", 3),
    "settling_time_5pct": ("settling ±5 %", 1.0, "s", 3),
    "settling_time_band": ("settling band", 1.0, "s", 3),
    "rms_tau": ("RMS τ", 1.0, "N·m", 2),
    "peak_tau": ("peak |τ|", 1.0, "N·m", 2),
    "tau_variation_per_s": ("τ variation", 1.0, "N·m/s", 1),
    "time_at_limit_s": ("at τ limit", 1.0, "s", 3),
    "rms_q_error": ("RMS q̂ − q", 1e3, "mrad", 4),
    "rms_qd_error": ("RMS q̂̇ − q̇", 1.0, "rad/s", 4),
    "rms_d_error": ("RMS d̂ − d", 1.0, "N·m", 3),
    "rms_d_error_after": ("RMS d̂ − d after", 1.0, "N·m", 3),
}
COMPARED = ("mean_abs_e", "mean_abs_e_after", "max_abs_e", "settling_time_5pct", "rms_tau", "tau_variation_per_s")


def short_joint(name: str) -> str:
    return name.removesuffix("_joint")


def fmt(value: float, metric: str) -> str:
    _, scale, _, decimals = SHOWN[metric]
    return "—" if not np.isfinite(value) else f"{value * scale:.{decimals}f}"


def summary_table(result) -> Table:
    """The per-joint table printed after `hilctl run`."""
    s = result.summary
    truth = "true" if result.with_truth else "measured"
    table = Table(
        title=f"{shown(result.profile_name)} · {result.controller} (observer {result.observer}) · "
              f"{result.simulated_s:.2f} s in {result.wall_s:.2f} s wall",
        title_justify="left",
        caption=f"e = q_d − q ({truth} q); 'after' = t ≥ {result.transient_s:g} s",
        caption_justify="left",
    )
    table.add_column("joint", no_wrap=True)
    for header in ("RMS e\nmrad", "max |e|\nmrad", "mean |e|\nafter, mrad", "RMS τ\nN·m", "peak |τ|\nN·m"):
        table.add_column(header, justify="right")
    for i, name in enumerate(result.joint_names):
        after = s.mean_e_after[i]
        table.add_row(
            f"{i + 1} {shown(short_joint(name))}",
            f"{s.rms_e[i] * 1e3:.3f}",
            f"{s.max_e[i] * 1e3:.3f}",
            "—" if np.isnan(after) else f"{after * 1e3:.3f}",
            f"{s.rms_tau[i]:.2f}",
            f"{s.peak_tau[i]:.2f}",
        )
    return table


def _metric_table(title: str, joints: list[str], values: dict[str, np.ndarray], metrics) -> Table:
    """Metrics as rows, joints as columns: fits a terminal for six joints."""
    table = Table(title=title, title_justify="left")
    table.add_column("metric", no_wrap=True)
    table.add_column("unit")
    for i, name in enumerate(joints):
        table.add_column(f"{i + 1}\n{shown(short_joint(name))}", justify="right")
    for m in metrics:
        label, _, unit, _ = SHOWN[m]
        table.add_row(label, unit, *(fmt(v, m) for v in values[m]))
    return table


def _timing_line(t: dict | None, config: dict) -> str:
    if t is None:
        return "stepped simulation clock: no real-time figures" if config.get("plant") == "sim" else "no /hil/timing"
    us = 1e6
    return (f"lateness mean {t['mean'] * us:.0f} µs, std {t['std'] * us:.0f}, p50 {t['p50'] * us:.0f}, "
            f"p99 {t['p99'] * us:.0f}, max {t['max'] * us:.0f} µs; {t['missed']} missed periods; "
            f"compute p50 {t['compute_p50'] * us:.0f} µs")


def report_view(r: RunReport) -> Group:
    c = r.config
    header = Table.grid(padding=(0, 2))
    header.add_column(style="bold")
    header.add_column()
    rows = [
        ("log", shown(r.path) + ("" if r.complete else "  [yellow](cut short: recovered)[/yellow]")),
        ("profile", shown(c.get("profile_name", "?"))),
        ("controller", shown(f"{c.get('controller', '?')} (observer {c.get('observer', '?')})")),
        ("plant", shown(c.get("plant", "?"))),
        ("seed", shown(c.get("seed", "?"))),
        ("duration", shown(f"{c.get('duration_s', '?')} s at {c.get('rate_hz', '?')} Hz; {r.cycles} cycles logged")),
        ("errors", f"e = q_d − {r.error_reference} ({'true' if r.error_reference == 'q_true' else 'measured'}"
                   f" position); 'after' = t ≥ {r.transient_s:g} s; band ±{r.band_rad * 1e3:g} mrad"),
        ("timing", _timing_line(r.timing, c)),
    ]
    for key, value in rows:
        header.add_row(key, value)
    parts = [header, _metric_table("tracking and torque", r.joint_names, r.metrics, METRICS)]
    if r.observer is not None:
        against = ("the nominal model's inverse-dynamics residual" if r.observer_reference == "d_residual"
                   else "ground truth")
        parts.append(_metric_table(f"observer estimation error (against {against})", r.joint_names,
                                   r.observer, OBSERVER_METRICS))
    events = Table(title="events", title_justify="left")
    for col in ("t (s)", "kind", "reason", "detail"):
        events.add_column(col)
    for e in r.events:
        style = "red" if e.get("kind") == "fault" else None
        t = e.get("t")
        events.add_row(f"{t:.3f}" if isinstance(t, (int, float)) else shown(t),
                       *(shown(e.get(key, "")) for key in ("kind", "reason", "detail")), style=style)
    parts.append(events)
    return Group(*parts)


def comparison_view(comp: Comparison, metrics=COMPARED) -> Group:
    """One table per metric: joints as rows, runs as columns, % improvement over the baseline."""
    joints = comp.runs[0].joint_names
    parts = [Text(f"baseline: {plain(comp.baseline)}; improvement = (baseline − run) / baseline, "
                  "positive = better (lower)", style="dim")]
    for m in metrics:
        label, _, unit, _ = SHOWN[m]
        table = Table(title=f"{label} ({unit}) — {METRICS[m].split(' [')[0]}", title_justify="left")
        table.add_column("joint", no_wrap=True)
        for lab in comp.labels:
            table.add_column(shown(lab), justify="right")
            if lab != comp.baseline:
                table.add_column("vs base", justify="right")
        for i, name in enumerate(joints):
            row = [f"{i + 1} {shown(short_joint(name))}"]
            for lab, run in zip(comp.labels, comp.runs, strict=True):
                row.append(fmt(run.metrics[m][i], m))
                if lab != comp.baseline:
                    pct = comp.improvement[lab][m][i]
                    row.append("—" if not np.isfinite(pct) else f"{pct:+.1f} %")
            table.add_row(*row)
        parts.append(table)
    return Group(*parts)


def preflight_table(rows, session, load: float, profile) -> Table:
    """What the arm says before torque is enabled, one row per joint."""
    where = session.describe()
    table = Table(title=f"preflight · {where} · bus load {load:.0%} at {profile.rate_hz:g} Hz "
                        f"(≤ {profile.bus.max_load:.0%} allowed)", title_justify="left")
    for col in ("joint", "answers", "q (rad)", "within limits", "fault", "motor's watchdog"):
        table.add_column(col)
    for i, r in enumerate(rows):
        table.add_row(f"{i + 1} {shown(short_joint(r.joint))}", "yes" if r.answered else "[red]no[/red]",
                      "—" if not r.answered else f"{r.q:+.4f}",
                      "yes" if r.within_limits else "[red]no[/red]", shown(r.fault or "none"), watchdog_cell(r.config))
    return table


def watchdog_cell(config: dict | None) -> str:
    """The motor's own watchdog as the configuration lock read it back (`hilctl motors` shows the rest)."""
    if not config:
        return "—"
    if config.get("timeout_s"):
        return f"{config['timeout_s'] * 1e3:g} ms"
    return "[yellow]" + shown(config.get("watchdog", "none")) + "[/yellow]"


def timing_table(result) -> Table:
    """Lateness of the real-time loop and what came back over the bus."""
    t = result.outcome.timing
    # Only a CAN run has replies; a simulation with timing was paced to the wall clock (a live view).
    title = "real-time loop" if result.replies is not None else "simulation paced to the wall clock"
    table = Table(title=title, title_justify="left", show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    if t.get("cycles"):
        table.add_row("lateness", f"mean {t['mean'] * 1e6:.0f} µs, std {t['std'] * 1e6:.0f}, p50 {t['p50'] * 1e6:.0f}, "
                                  f"p99 {t['p99'] * 1e6:.0f}, max {t['max'] * 1e6:.0f} µs")
    table.add_row("missed periods", str(t.get("missed", 0)))
    c = result.replies
    if c is not None:
        table.add_row("replies", f"{c.success_rate:.2%} of {c.expected} ({c.missing} missing, {c.late} late, "
                                 f"{c.malformed} malformed)")
    return table


def identification_table(result) -> Table:
    """`hilctl identify`'s validation: torque prediction error per joint, identified and original model."""
    v, est = result.validation, result.estimate
    table = Table(
        title=f"validation on a second trajectory ({len(v.t)} samples) · fit on {result.samples} samples, "
              f"weighted cond {est.condition:.1f}",
        title_justify="left",
        caption=f"τ filtered at {result.filter_hz:g} Hz; error = RMS(τ predicted − τ measured)",
        caption_justify="left",
    )
    table.add_column("joint", no_wrap=True)
    for header in ("RMS τ\nN·m", "identified\nN·m", "identified\n% of RMS τ", "original\nN·m",
                   "original\n% of RMS τ", "fit residual\nN·m"):
        table.add_column(header, justify="right")
    rms, ident, orig = v.torque_rms, v.rms(v.identified), v.rms(v.original)
    for i, name in enumerate(result.plan.robot.joint_names):
        table.add_row(f"{i + 1} {shown(short_joint(name))}", f"{rms[i]:.3f}", f"{ident[i]:.3f}",
                      f"{100 * ident[i] / rms[i]:.2f}", f"{orig[i]:.3f}", f"{100 * orig[i] / rms[i]:.2f}",
                      f"{est.residual_rms[i]:.3f}")
    return table
