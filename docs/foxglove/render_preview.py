"""Draws docs/figures/live-view.png: what a viewer of `hilctl run --live` receives, in the arrangement of
the shipped layout (hilctl-live.json). Not a screenshot of Foxglove (its app does not run on the machine
where this was made): a real run is served, the test suite's protocol client (tests/foxglove_ws.py)
subscribes like Foxglove does, and matplotlib plots the messages it decoded, on their timestamps.

    python docs/foxglove/render_preview.py [--duration 6]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(Path(__file__).parent))

from foxglove_ws import free_port, open_session  # noqa: E402
from make_layout import COLOURS, JOINTS, layout  # noqa: E402

from hilctl.cycle_codec import message_class  # noqa: E402
from hilctl.log import CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC  # noqa: E402

OUT = ROOT / "docs" / "figures" / "live-view.png"


def received(duration: float) -> tuple[dict, dict]:
    port = free_port()
    hilctl = Path(sys.executable).with_name("hilctl")
    with tempfile.TemporaryDirectory() as cwd:
        proc = subprocess.Popen([str(hilctl), "run", "--profile", "sim", "--duration", str(duration), "--live",
                                 f"127.0.0.1:{port}", "--live-wait"], cwd=cwd, stdout=subprocess.PIPE, text=True)
        with open_session(f"ws://127.0.0.1:{port}", alive=lambda: proc.poll() is None) as session:
            session.read_advertised({CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC})
            session.subscribe(CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC)
            messages = session.messages_until_closed()
            cls = message_class(session.schema_bytes(CYCLE_TOPIC))
        proc.communicate()
    t0 = messages[CYCLE_TOPIC][0].timestamp
    cycles = [cls.FromString(m.payload) for m in messages[CYCLE_TOPIC]]
    data = {"stamp": np.array([(m.timestamp - t0) * 1e-9 for m in messages[CYCLE_TOPIC]])}
    for name in ("e", "tau_applied", "d_hat", "d_true"):
        data[name] = np.array([list(getattr(c, name)) for c in cycles])
    timing = [json.loads(m.payload) | {"stamp": (m.timestamp - t0) * 1e-9} for m in messages[TIMING_TOPIC]]
    events = [json.loads(m.payload) | {"stamp": (m.timestamp - t0) * 1e-9} for m in messages[EVENT_TOPIC]]
    return data, {"timing": timing, "events": events}


def draw(data: dict, other: dict) -> None:
    panels = layout()["configById"]
    fig = plt.figure(figsize=(15, 9), facecolor="#15151a")
    plt.rcParams.update({"text.color": "#e0e0e0", "axes.labelcolor": "#e0e0e0", "xtick.color": "#a0a0a0",
                         "ytick.color": "#a0a0a0", "font.size": 8})
    grid = fig.add_gridspec(4, 5, width_ratios=[1.2, 1.2, 1, 1, 0.05], hspace=0.45, wspace=0.3)

    def axes(spec, title):
        ax = fig.add_subplot(spec, facecolor="#1e1e24")
        # The layout's titles in Unicode (as Foxglove shows them); matplotlib's fonts lack the combining hat.
        ax.set_title(title.replace("d̂", r"$\hat{d}$").replace("q̂", r"$\hat{q}$"), loc="left", fontsize=9)
        ax.grid(color="#333", lw=0.5)
        return ax

    t = data["stamp"]
    for row, (pid, field) in enumerate((("Plot!error", "e"), ("Plot!torque", "tau_applied"))):
        ax = axes(grid[row, 0:2], panels[pid]["foxglovePanelTitle"])
        for j in range(JOINTS):
            ax.plot(t, data[field][:, j], color=COLOURS[j], lw=1, label=f"joint {j + 1}")
        ax.legend(ncol=6, fontsize=7, loc="upper right", facecolor="#1e1e24", edgecolor="#333")
    ax = axes(grid[2, 0:2], panels["Plot!timing"]["foxglovePanelTitle"])
    stamps = np.array([r["stamp"] for r in other["timing"]])
    for series in panels["Plot!timing"]["paths"]:
        key = series["value"].rsplit(".", 1)[1]
        ax.plot(stamps, [r[key] * 1e6 for r in other["timing"]], color=series["color"], lw=0.8, label=series["label"])
    ax.set_ylabel("µs (Foxglove plots s)")
    ax.legend(ncol=4, fontsize=7, loc="upper right", facecolor="#1e1e24", edgecolor="#333")
    ax = axes(grid[3, 0:2], "events (/hil/events)")
    ax.set_yticks([])
    for e in other["events"]:
        ax.axvline(e["stamp"], color="#e0a030")
        ax.text(e["stamp"], 0.5, f" {e['kind']}: {e['reason']}", fontsize=8, va="center")
    ax.set_xlim(t[0] - 0.2, t[-1] + 0.8)
    for j in range(JOINTS):
        ax = axes(grid[j // 2, 2 + j % 2],
                  panels[f"Plot!disturbance{j + 1}"]["foxglovePanelTitle"])
        ax.plot(t, data["d_hat"][:, j], color=COLOURS[0], lw=1, label=r"$\hat{d}$ (estimate)")
        ax.plot(t, data["d_true"][:, j], color=COLOURS[3], lw=1, ls="--", label="d (true)")
        if j == 0:
            ax.legend(fontsize=7, facecolor="#1e1e24", edgecolor="#333")
    ax = axes(grid[3, 2:4], "")
    ax.axis("off")
    ax.text(0, 0.9, "Not a Foxglove screenshot: the messages a viewer of\n`hilctl run --profile sim --live` "
            f"received ({len(t)} on /hil/cycle, {len(stamps)} on /hil/timing),\ndecoded with the advertised schema "
            "and drawn with matplotlib in the\narrangement of docs/foxglove/hilctl-live.json. x: s since the first "
            "message.", fontsize=8, va="top")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=90, facecolor=fig.get_facecolor())
    print(f"wrote {OUT}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=6.0)
    draw(*received(parser.parse_args().duration))
