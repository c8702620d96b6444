"""`hilctl report SWEEP_DIR`: a sweep's results table summarised over seeds, and its figures.

A group is one strategy at one set of parameter values; its seeds are the repetitions. For one metric
(one number per point: the mean over joints, the worst joint, or one joint) each group gets the mean,
the sample standard deviation and the worst case (metrics are lower-is-better, so the largest) over
the seeds whose run completed; a run stopped by a safety fault counts as a fault, not as a value. The
best point is the group of lowest mean among those without a fault.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Group as RichGroup
from rich.table import Table
from rich.text import Text

from hilctl.errors import HilctlError, ProfileError
from hilctl.profile import read_yaml_mapping
from hilctl.registry import JOINT_AGGREGATES
from hilctl.render import SHOWN, short_joint
from hilctl.report import METRICS, OBSERVER_METRICS
from hilctl.sweep_folder import MANIFEST, POINTS, TABLE, columns, read_manifest, read_rows
from hilctl.text import plain, shown

MAX_BOXES = 30  # more groups than this and the box plot pools each strategy's


@dataclass
class GroupStats:
    controller: str
    params: dict[str, str]  # swept key → value as in the table
    seeds: list[int]  # every finished seed
    values: np.ndarray  # the metric of each completed seed
    value_seeds: list[int]
    faults: int

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if len(self.values) else math.nan

    @property
    def std(self) -> float:
        return float(np.std(self.values, ddof=1)) if len(self.values) > 1 else math.nan

    @property
    def worst(self) -> float:
        return float(np.max(self.values)) if len(self.values) else math.nan

    @property
    def worst_seed(self) -> int | None:
        ok = np.isfinite(self.values)
        return self.value_seeds[int(np.argmax(np.where(ok, self.values, -np.inf)))] if ok.any() else None

    def to_json(self) -> dict:
        return {"controller": self.controller, "params": {k: _number(v) for k, v in self.params.items()},
                "seeds": len(self.seeds), "completed": len(self.values), "faults": self.faults,
                "mean": _finite(self.mean), "std": _finite(self.std), "worst": _finite(self.worst),
                "worst_seed": self.worst_seed}


@dataclass
class SweepSummary:
    folder: Path
    manifest: dict
    metric: str
    joint: str  # "mean", "max" or a joint's name
    rows: list[dict[str, str]]
    groups: list[GroupStats]
    ignored: dict[str, int] = field(default_factory=dict)  # rows left out: duplicated, unknown, malformed

    @property
    def best(self) -> GroupStats | None:
        ok = [g for g in self.groups if g.faults == 0 and len(g.values) and np.isfinite(g.mean)]
        return min(ok, key=lambda g: g.mean) if ok else None

    @property
    def params(self) -> list[str]:
        return list(self.manifest["params"])

    def why_no_best(self) -> str:
        """Why `best` is None, for people."""
        clean = [g for g in self.groups if g.faults == 0 and len(g.values)]
        if not clean:
            return "every group has a fault or no completed run"
        keys = {(g.controller, *(g.params[p] for p in self.params)) for g in clean}
        rows = [r for r in self.rows if (r["controller"], *(r[p] for p in self.params)) in keys]
        joints = self.manifest["joints"]
        # An "_after" metric averages the samples at t ≥ transient_s: a run that ends sooner has none, while
        # its whole-run twin (the same average from t = 0) still ranks it.
        whole = self.metric.removesuffix("_after")
        if whole == self.metric or not all(
                not np.isfinite(_point_value(r, self.metric, self.joint, joints))
                and np.isfinite(_point_value(r, whole, self.joint, joints)) for r in rows):
            return f"{self.metric} is undefined in every group without a fault"
        ran = max(float(r["simulated_s"]) for r in rows)
        transients = _transients(self.folder, rows, self.params)
        transient = (f" of {min(transients):g} s" if len(set(transients)) == 1
                     else f" of {min(transients):g}–{max(transients):g} s" if transients else "")
        return (f"every run ended by {ran:g} s, before its transient_s{transient}: {self.metric}, measured after the "
                f"transient, is undefined; rank on the whole run with `hilctl report {self.folder} --metric {whole}`, "
                "or sweep runs longer than transient_s")

    def point_values(self) -> np.ndarray:
        """The metric of every row (NaN for a faulted run), in table order."""
        return np.array([_point_value(r, self.metric, self.joint, self.manifest["joints"]) if _completed(r)
                         else math.nan for r in self.rows])

    def to_json(self) -> dict:
        best = self.best
        return {"sweep": str(self.folder), "id": self.manifest["sweep"], "points": self.manifest.get("points"),
                "finished": len(self.rows), "metric": self.metric, "description": _describe_metric(self.metric),
                "joint": self.joint, "params": self.params, "groups": [g.to_json() for g in self.groups],
                "ignored_rows": self.ignored,
                "best": None if best is None else best.to_json()}


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _number(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _completed(row: dict[str, str]) -> bool:
    return row["outcome"] == "completed"


def _describe_metric(metric: str) -> str:
    return {**METRICS, **OBSERVER_METRICS}[metric]


def _transients(folder: Path, rows: list[dict[str, str]], params: list[str]) -> list[float]:
    """The transient_s of these rows' points: the grid's own column where the sweep varies it, else the one
    value their profiles share (they differ in the grid's keys alone), from the first points/ID.yaml that
    can be read (none: an empty list)."""
    if "transient_s" in params:
        return [float(r["transient_s"]) for r in rows]
    for row in rows:
        try:
            value = read_yaml_mapping(folder / POINTS / f"{row['point']}.yaml", "a point's profile").get("transient_s")
        except ProfileError:
            continue
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return [float(value)]
    return []


def _joint_choice(joint: str, joints: list[str]) -> str:
    if joint in JOINT_AGGREGATES:
        return joint
    names = [short_joint(j) for j in joints]
    if joint.isdigit() and 1 <= int(joint) <= len(joints):
        return joints[int(joint) - 1]
    for name, short in zip(joints, names, strict=True):
        if joint in (name, short):
            return name
    raise HilctlError(f"--joint {joint}: expected {', '.join(JOINT_AGGREGATES)}, a joint number 1–{len(joints)} "
                      f"or a name ({', '.join(names)})")


def _point_value(row: dict[str, str], metric: str, joint: str, joints: list[str]) -> float:
    values = np.array([float(row[f"{metric}.j{j + 1}"]) for j in range(len(joints))])
    if joint == "mean":
        return float(np.mean(values))
    if joint == "max":
        return float(np.max(values))
    return float(values[joints.index(joint)])


def _sort_key(value: str):
    number = _number(value)
    return (0, number, "") if isinstance(number, (int, float)) else (1, 0, value)


def summarise(folder: Path, metric: str | None = None, joint: str = "mean") -> SweepSummary:
    """metric None: mean_abs_e_after, or for a replay sweep (which tunes an observer) rms_d_error_after."""
    manifest = read_manifest(folder)
    if metric is None:
        metric = "rms_d_error_after" if manifest.get("replay_of") else "mean_abs_e_after"
    if metric not in METRICS and metric not in OBSERVER_METRICS:
        raise HilctlError(f"--metric {metric}: unknown; one of {', '.join([*METRICS, *OBSERVER_METRICS])}")
    joints = list(manifest["joints"])
    joint = _joint_choice(joint, joints)
    header = columns(list(manifest["params"]), len(joints), list(manifest.get("draws") or []))
    rows, ignored = _usable_rows(folder, manifest, [dict(zip(header, r, strict=True))
                                                    for r in read_rows(folder / TABLE, header)])
    if not rows:
        raise HilctlError(f"{folder / TABLE}: no finished points yet (run the sweep, or resume it)")
    order = {c: i for i, c in enumerate(manifest["controllers"])}
    params = list(manifest["params"])
    grouped: dict[tuple, GroupStats] = {}
    for r in rows:
        key = (r["controller"], *(r[p] for p in params))
        g = grouped.setdefault(key, GroupStats(r["controller"], {p: r[p] for p in params}, [], np.zeros(0), [], 0))
        g.seeds.append(int(r["seed"]))
        if _completed(r):
            g.values = np.append(g.values, _point_value(r, metric, joint, joints))
            g.value_seeds.append(int(r["seed"]))
        else:
            g.faults += 1
    groups = sorted(grouped.values(), key=lambda g: (order.get(g.controller, len(order)), g.controller,
                                                    *(_sort_key(g.params[p]) for p in params)))
    rows.sort(key=lambda r: (order.get(r["controller"], len(order)), *(_sort_key(r[p]) for p in params),
                             int(r["seed"])))
    return SweepSummary(folder, manifest, metric, joint, rows, groups, ignored)


def _usable_rows(folder: Path, manifest: dict, rows: list[dict[str, str]]) -> tuple[list[dict[str, str]], dict]:
    """The rows that count: each point once (a table appended to twice, by hand or by two sweeps of old,
    repeats rows), a point of this sweep (points/ID.yaml; a strategy it ran), and cells that parse."""
    known = {p.stem for p in (folder / POINTS).glob("*.yaml")} if (folder / POINTS).is_dir() else None
    controllers = set(manifest["controllers"])
    metric_keys = [k for k in (rows[0] if rows else {}) if "." in k and k.split(".")[0] in {**METRICS,
                                                                                               **OBSERVER_METRICS}]
    kept, seen, ignored = [], set(), {"duplicated": 0, "unknown": 0, "malformed": 0}
    for r in rows:
        if r["point"] in seen:
            ignored["duplicated"] += 1
            continue
        if (known is not None and r["point"] not in known) or r["controller"] not in controllers:
            ignored["unknown"] += 1
            continue
        try:
            int(r["seed"])
            for k in metric_keys:
                float(r[k])
        except ValueError:
            ignored["malformed"] += 1
            continue
        seen.add(r["point"])
        kept.append(r)
    return kept, {k: v for k, v in ignored.items() if v}


# --- the table for people ---------------------------------------------------------------------------


def _scaled(metric: str) -> tuple[str, float, str, int]:
    return SHOWN[metric]


def _joint_text(joint: str) -> str:
    return {"mean": "mean over joints", "max": "worst joint"}.get(joint, f"joint {short_joint(joint)}")


def summary_view(s: SweepSummary) -> RichGroup:
    label, scale, unit, decimals = _scaled(s.metric)
    m = s.manifest

    def fmt(x: float) -> str:
        return "—" if not np.isfinite(x) else f"{x * scale:.{decimals}f}"

    total = m.get("points")
    table = Table(title=f"sweep {shown(m['sweep'])} · {label} ({unit}), {_joint_text(s.joint)} · over seeds",
                  title_justify="left",
                  caption=f"{len(s.rows)} of {shown(total)} points finished"
                          + "".join(f", {n} {why} rows ignored" for why, n in s.ignored.items())
                          + "; std: sample standard deviation; worst: the largest (every metric is lower-is-better)",
                  caption_justify="left")
    table.add_column("strategy", no_wrap=True)
    for p in s.params:
        table.add_column(shown(p), justify="right")
    for head in ("seeds", "mean", "± std", "worst", "worst seed", "faults"):
        table.add_column(head, justify="right")
    best = s.best
    for g in s.groups:
        table.add_row(shown(g.controller), *(shown(g.params[p]) for p in s.params), str(len(g.seeds)), fmt(g.mean),
                      fmt(g.std), fmt(g.worst), "—" if g.worst_seed is None else str(g.worst_seed),
                      str(g.faults) if g.faults else "", style="bold" if g is best else None)
    parts = [Text(plain(f"{s.folder}: profile {m.get('profile')}, {', '.join(map(str, m['controllers']))}; "
                        f"{len(m['seeds'])} seeds ({_seed_text(m['seeds'])})"), style="dim"), table]
    if best is None:
        parts.append(Text(plain(f"best point: none ({s.why_no_best()})")))
    else:
        where = ", ".join(f"{p}={best.params[p]}" for p in s.params)
        parts.append(Text(plain(f"best point: {best.controller}" + (f" at {where}" if where else ""))
                          + f": {label} {fmt(best.mean)} ± {fmt(best.std)} {unit}, worst {fmt(best.worst)}"))
    return RichGroup(*parts)


def _seed_text(seeds: list[int]) -> str:
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}…{seeds[-1]}"
    return ", ".join(map(str, seeds))


# --- figures ----------------------------------------------------------------------------------------


def _figure(title: str):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hilctl.plots import DPI

    fig = Figure(figsize=(9.0, 5.5), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title, fontsize=12)
    return fig


def _save(fig, out_dir: Path, name: str) -> Path:
    from hilctl.plots import DPI, PNG_COMPRESS_LEVEL

    path = out_dir / name
    fig.savefig(path, dpi=DPI, format="png", pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return path


def _file_part(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def figures(s: SweepSummary, out_dir: Path) -> list[Path]:
    """sweep-METRIC-vs-PARAM.png for each swept parameter (every seed as a dot; on grid parameters the
    mean ± std over seeds as a line) and sweep-METRIC-box.png (each strategy over all its points)."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilctlError(f"cannot write figures to {out_dir}: {exc.strerror}") from None
    from matplotlib.patches import Patch

    from hilctl.plots import RUN_COLORS

    label, scale, unit, _ = _scaled(s.metric)
    ylabel = f"{label}, {_joint_text(s.joint)} [{unit}]"
    values = s.point_values() * scale
    controllers = list(dict.fromkeys(r["controller"] for r in s.rows))
    colors = {c: RUN_COLORS[i % len(RUN_COLORS)] for i, c in enumerate(controllers)}
    grid_keys = set(s.manifest.get("grid") or {})
    seeds = len(s.manifest["seeds"])
    paths = []
    for p in s.params:
        raw = [r[p] for r in s.rows]
        numeric = all(isinstance(_number(v), (int, float)) for v in raw)
        categories = sorted(set(raw), key=_sort_key)
        x = np.array([float(v) for v in raw]) if numeric else np.array([categories.index(v) for v in raw], float)
        others = [q for q in s.params if q != p]
        fig = _figure(f"{label} against {p}" + (f" (pooled over {', '.join(others)})" if others else ""))
        ax = fig.subplots()
        for c in controllers:
            mine = np.array([r["controller"] == c for r in s.rows]) & np.isfinite(values)
            ax.scatter(x[mine], values[mine], s=14, alpha=0.35, color=colors[c], linewidths=0)
            if p in grid_keys:
                xs = np.unique(x[mine])
                means = [values[mine & (x == v)].mean() for v in xs]
                stds = [values[mine & (x == v)].std(ddof=1) if (mine & (x == v)).sum() > 1 else 0.0 for v in xs]
                ax.errorbar(xs, means, yerr=stds, color=colors[c], marker="o", capsize=3, linewidth=1.5,
                            label=f"{c} (mean ± std over {seeds} seeds)")
            else:
                ax.plot([], [], "o", color=colors[c], label=c)
        if numeric and x.min() > 0 and x.max() / x.min() >= 30:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(categories)), categories)
        _log_if_wide(ax, values)
        ax.set_xlabel(p)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3, linewidth=0.6)
        _legend(fig, ax.get_legend_handles_labels()[0])
        paths.append(_save(fig, out_dir, f"sweep-{s.metric}-vs-{_file_part(p)}.png"))
    # A box per strategy and parameter set, over its seeds, while that stays readable; else per strategy.
    per_group = len(s.groups) <= MAX_BOXES
    fig = _figure(f"{label} over seeds, per strategy" + (" and parameter set" if s.params else "") if per_group
                  else f"{label} per strategy, over every seed and parameter set")
    ax = fig.subplots()
    if per_group:
        data = [g.values * scale for g in s.groups]
        owners = [g.controller for g in s.groups]
        names = [", ".join(f"{g.params[p]}" for p in s.params) or g.controller for g in s.groups]
    else:
        data = [values[np.array([r["controller"] == c for r in s.rows]) & np.isfinite(values)] for c in controllers]
        owners, names = controllers, [f"{c}\n({len(d)} runs)" for c, d in zip(controllers, data, strict=True)]
    # Strategies side by side with a gap between them.
    positions = np.arange(len(data)) + np.cumsum([i > 0 and owners[i] != owners[i - 1] for i in range(len(data))])
    box = ax.boxplot([d[np.isfinite(d)] for d in data], positions=positions, showmeans=True, patch_artist=True)
    ax.set_xticks(positions, names, rotation=30 if per_group and s.params else 0, fontsize=8 if per_group else 10)
    for patch, c in zip(box["boxes"], owners, strict=True):
        patch.set_facecolor(colors[c])
        patch.set_alpha(0.45)
    if per_group and s.params:
        ax.set_xlabel(", ".join(s.params))
        _legend(fig, [Patch(facecolor=colors[c], alpha=0.45, label=c) for c in controllers])
    _log_if_wide(ax, values)
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3, linewidth=0.6)
    paths.append(_save(fig, out_dir, f"sweep-{s.metric}-box.png"))
    return paths


def _legend(fig, handles: list) -> None:
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4), frameon=False, fontsize=9)


def _log_if_wide(ax, values: np.ndarray) -> None:
    """Strategies an order of magnitude apart share an axis only on a log scale."""
    v = values[np.isfinite(values)]
    if v.size and v.min() > 0 and v.max() / v.min() >= 30:
        ax.set_yscale("log")


def is_sweep(path: Path) -> bool:
    try:
        return path.is_dir() and (path / MANIFEST).is_file()
    except (OSError, ValueError):  # a name too long, a NUL: not a folder; the log reader says why
        return False
