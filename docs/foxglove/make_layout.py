"""Writes docs/foxglove/hilctl-live.json, the Foxglove layout for a hilctl run, live or from its log.

    python docs/foxglove/make_layout.py

The layout is in the form Foxglove's "Import from file…" takes (and "Export…" writes): panel configs
by id, and the arrangement as a tree of splits. Left: the tracking error e and the applied torque τ of
every joint, the loop's timing (/hil/timing: lateness and the compute phases). Right: the disturbance
estimate d̂ against the true disturbance d (simulation and emulated arm only) joint by joint, and the
events (start, stop, fault, info) as a timeline and the last one in full. Every series is stamped with
the message's log time (receive time, live), so the same layout reads a log after the run.
"""

from __future__ import annotations

import json
from pathlib import Path

JOINTS = 6
OUT = Path(__file__).with_name("hilctl-live.json")
# Colours of joints 1..6 (matplotlib's tab10, as hilctl's own figures).
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def series(path: str, label: str, colour: str, dashed: bool = False) -> dict:
    out = {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label, "color": colour}
    return out | ({"lineStyle": "dashed"} if dashed else {})


def plot(title: str, paths: list[dict]) -> dict:
    return {"paths": paths, "foxglovePanelTitle": title, "showLegend": True, "legendDisplay": "floating",
            "showXAxisLabels": True, "showYAxisLabels": True, "isSynced": True, "xAxisVal": "timestamp",
            "followingViewWidth": 10}


def per_joint(field: str) -> list[dict]:
    return [series(f"/hil/cycle.{field}[{j}]", f"joint {j + 1}", COLOURS[j]) for j in range(JOINTS)]


def split(direction: str, first, second, percent: float = 50) -> dict:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percent}


def layout() -> dict:
    panels = {
        "Plot!error": plot("tracking error e = q_d − q̂ [rad]", per_joint("e")),
        "Plot!torque": plot("applied torque τ [N·m]", per_joint("tau_applied")),
        "Plot!timing": plot("loop timing [s] (/hil/timing)", [
            series("/hil/timing.lateness", "lateness", COLOURS[3]),
            series("/hil/timing.observe", "observer", COLOURS[0]),
            series("/hil/timing.control", "controller", COLOURS[2]),
            series("/hil/timing.read", "plant exchange", COLOURS[1]),
        ]),
        "StateTransitions!events": {"paths": [{"value": "/hil/events.kind", "timestampMethod": "receiveTime",
                                               "label": "event"}],
                                    "isSynced": True, "foxglovePanelTitle": "events"},
        "RawMessages!events": {"topicPath": "/hil/events", "diffEnabled": False, "diffMethod": "custom",
                               "diffTopicPath": "", "showFullMessageForDiff": False, "expansion": "all",
                               "foxglovePanelTitle": "last event"},
    }
    for j in range(JOINTS):
        panels[f"Plot!disturbance{j + 1}"] = plot(f"joint {j + 1}: d̂ against d [N·m]", [
            series(f"/hil/cycle.d_hat[{j}]", "d̂ (estimate)", COLOURS[0]),
            series(f"/hil/cycle.d_true[{j}]", "d (true)", COLOURS[3], dashed=True),
        ])
    rows = [split("row", f"Plot!disturbance{j + 1}", f"Plot!disturbance{j + 2}") for j in range(0, JOINTS, 2)]
    disturbances = split("column", rows[0], split("column", rows[1], rows[2]), 100 / 3)
    events = split("row", "StateTransitions!events", "RawMessages!events", 60)
    left = split("column", "Plot!error", split("column", "Plot!torque", "Plot!timing"), 100 / 3)
    right = split("column", disturbances, events, 78)
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": split("row", left, right, 45)}


def text() -> str:
    return json.dumps(layout(), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    OUT.write_text(text(), encoding="utf-8")
    print(f"wrote {OUT}")
