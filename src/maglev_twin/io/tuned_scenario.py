"""The scenario data a tuning writes: the original mapping with the tuned PID gains, and the
lift-off scenario that checks it (from the pads, no events or move)."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

from ..model.parameters import CHANNELS, Gains

TUNED_KEYS = ("kp", "ki", "kd")
DIGITS = 6
"""Significant digits of the written gains."""
LIFTOFF_DURATION = 0.2
"""s: length of the lift-off check (the paper's fig. 6 runs)."""


def _table(node: dict[str, Any], *path: str) -> dict[str, Any]:
    for key in path:
        node = node.setdefault(key, {})
    return node


def tuned_scenario_data(data: Mapping[str, Any], kind: str, gains: Mapping[str, Gains],
                        note: str) -> dict[str, Any]:
    """A copy of scenario `data` with `gains` (by group: vertical/lateral, channel or mode;
    DIGITS significant digits) written where the scenario's controller reads them; `note` is
    appended to the description and "_tuned" to the name."""
    out = copy.deepcopy(dict(data))
    head = _table(out, "scenario")
    head["name"] = f"{head.get('name', 'scenario')}_tuned"
    head["description"] = (f"{head.get('description', '')} | {note}".strip(" |"))
    for group, g in gains.items():
        values = {k: float(f"{getattr(g, k):.{DIGITS}g}") for k in TUNED_KEYS}
        if kind == "modal":
            _table(out, "controller", "modes", group).update({**values, "td": g.td})
        elif group in CHANNELS:
            _table(out, "parameters", "control", "channels", group).update(values)
        else:
            _table(out, "parameters", "control", group).update(values)
            # per-direction gains replace the channels' own (their td stays)
            channels = out["parameters"]["control"].get("channels", {})
            for ch in (CHANNELS[:4] if group == "vertical" else CHANNELS[4:]):
                for k in TUNED_KEYS:
                    channels.get(ch, {}).pop(k, None)
                if ch in channels and not channels[ch]:
                    del channels[ch]
    return out


def liftoff_data(data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of scenario `data` that lifts off from the pads for LIFTOFF_DURATION with no
    events and no move (the tuned gains' lift-off check)."""
    out = copy.deepcopy(dict(data))
    out["initial"] = {"on_pads": True}
    out.pop("events", None)
    out.pop("motor", None)
    _table(out, "simulation")["duration"] = LIFTOFF_DURATION
    return out


def gains_dict(gains: Mapping[str, Gains]) -> dict[str, dict[str, float]]:
    """JSON-ready gains by group."""
    return {k: asdict(g) for k, g in gains.items()}


__all__ = ["LIFTOFF_DURATION", "gains_dict", "liftoff_data", "tuned_scenario_data"]
