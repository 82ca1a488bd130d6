"""Verdict and metrics of a run, from its logged arrays (pure numpy).

Definitions (u = displacement of a magnet point from nominal along its pair axis, so the gap
error is -u; "contact" = any skid touching a pad; the final window is the last
FINAL_WINDOW_FRACTION of the simulated time). Checked in this order:

1. ``unstable``: the run was ended early by divergence detection (non-finite state, MuJoCo's
   bad-acceleration warning, a skid more than mjcf.CONTACT_ALLOWANCE into a pad, or
   MAX_STRIKES pad strikes after lift-off, i.e. an oscillation grown to the stops).
2. ``touchdown``: contact in any sample of the final window (resting on the pads, never lifted,
   or fell / struck again).
3. ``saturated``: no contact, but some channel's control current is at its limit in at least
   SATURATION_FRACTION of the final window's samples.
4. ``levitated``: no contact, and every |u| <= LEVITATED_BAND x nominal gap over the final
   window.
5. otherwise ``unstable`` (free of the pads but outside the band: sustained oscillation/drift).

Metrics: ``settling_time_s`` = earliest time after which every magnet's |u| stays within
SETTLING_BAND x nominal gap to the end (0 if it never left that band, null if not settled);
``overshoot_ratio`` per channel = the largest excursion past nominal, opposite to the initial
offset, divided by that offset (dimensionless; null for channels starting within 1 µm of
nominal); ``steady_state_gap_error_m`` = mean gap
minus nominal gap over the final window; ``peak_current_A`` = max |i|; ``peak_deviation_m`` =
max |u|. All metrics are taken at the logged samples (every log_interval steps).
``current_limits_A`` holds the current limits in force, per channel, as
[[from s, low A, high A], ...] (they change only with a current_limit fault).

:func:`describe` turns a summary into the one line `maglev-twin simulate` prints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..model.parameters import CHANNELS

FINAL_WINDOW_FRACTION = 0.2
LEVITATED_BAND = 0.1
SETTLING_BAND = 0.05
SATURATION_FRACTION = 0.2
MAX_STRIKES = 3
OFFSET_FOR_OVERSHOOT = 1e-6


def _by_channel(values: np.ndarray | list[float | None]) -> dict[str, float | None]:
    return {c: (None if v is None else float(v)) for c, v in zip(CHANNELS, values, strict=True)}


def contact_events(t: np.ndarray, contact: np.ndarray) -> tuple[float | None, list[float]]:
    """(lift-off time, strike times): first sample free of the pads, later contact onsets (s)."""
    free = np.flatnonzero(~contact)
    if free.size == 0:
        return None, []
    first = free[0]
    onsets = np.flatnonzero(contact[first + 1:] & ~contact[first:-1]) + first + 1
    return float(t[first]) if first > 0 else None, [float(t[k]) for k in onsets]


def summarize(t: np.ndarray, u_magnet: np.ndarray, current: np.ndarray, contact: np.ndarray,
              limits: tuple[np.ndarray, np.ndarray], gap: np.ndarray,
              divergence: tuple[float, str] | None = None) -> dict[str, Any]:
    """Verdict, metrics and events (dict, JSON-ready) of a run.

    t (n,) s; u_magnet (n, 6) m; current (n, 6) A; contact (n,) bool; limits (low, high) (6,)
    A; gap (6,) nominal gaps m; divergence = (time s, reason) if the run was ended early.
    """
    n = t.size
    start = t[0] + (1.0 - FINAL_WINDOW_FRACTION) * (t[-1] - t[0])
    final = t >= start
    # channel-major copies: numpy reduces (n, 6) along its rows 10-20x slower than (6, n)
    u_ch = np.ascontiguousarray(u_magnet.T)
    abs_u = np.abs(u_ch)
    low, high = (np.ascontiguousarray(np.broadcast_to(lim, (n, len(CHANNELS))).T)
                 for lim in limits)
    current_ch = np.ascontiguousarray(current.T)
    at_limit = (current_ch >= high - 1e-12) | (current_ch <= low + 1e-12)
    sat_fraction = at_limit[:, final].mean(axis=1)
    settled = np.all(abs_u <= SETTLING_BAND * gap[:, None], axis=0)
    outside = np.flatnonzero(~settled)
    if settled[-1] and divergence is None:
        settling_time = float(t[outside[-1] + 1]) if outside.size else float(t[0])
    else:
        settling_time = None
    lift, strikes = contact_events(t, contact)

    if divergence is not None:
        verdict = "unstable"
    elif contact[final].any():
        verdict = "touchdown"
    elif np.any(sat_fraction >= SATURATION_FRACTION):
        verdict = "saturated"
    elif (abs_u[:, final] <= LEVITATED_BAND * gap[:, None]).all():
        verdict = "levitated"
    else:
        verdict = "unstable"

    events: list[dict[str, Any]] = []
    if lift is not None:
        events.append({"time_s": lift, "kind": "lift_off", "detail": "all skids free"})
    events += [{"time_s": s, "kind": "touchdown", "detail": "skid strikes a pad"}
               for s in strikes]
    for k, c in enumerate(CHANNELS):
        hits = np.flatnonzero(at_limit[k])
        if hits.size:
            events.append({"time_s": float(t[hits[0]]), "kind": "saturation_onset",
                           "detail": f"{c} current at its limit"})
    if divergence is not None:
        events.append({"time_s": divergence[0], "kind": "divergence", "detail": divergence[1]})
    events.sort(key=lambda e: e["time_s"])

    if divergence is not None:
        event_time = divergence[0]
    elif verdict == "touchdown" and strikes:
        event_time = strikes[-1]
    else:
        event_time = None

    u0 = u_ch[:, 0]
    overshoot: list[float | None] = []
    for k in range(len(u0)):
        if abs(u0[k]) < OFFSET_FOR_OVERSHOOT:
            overshoot.append(None)
        else:
            past = -np.sign(u0[k]) * u_ch[k]
            overshoot.append(max(0.0, float(past.max())) / abs(u0[k]))
    return {
        "verdict": verdict,
        "settling_time_s": settling_time,
        "overshoot_ratio": _by_channel(overshoot),
        "steady_state_gap_error_m": _by_channel(-u_ch[:, final].mean(axis=1)),
        "peak_current_A": _by_channel(np.abs(current_ch).max(axis=1)),
        "peak_deviation_m": _by_channel(abs_u.max(axis=1)),
        "saturation_fraction_final": _by_channel(sat_fraction),
        "event_time_s": event_time,
        "events": events,
        "samples": int(n),
        "current_limits_A": current_limit_schedule(t, low, high),
    }


def current_limit_schedule(t: np.ndarray, low: np.ndarray, high: np.ndarray
                           ) -> dict[str, list[list[float]]]:
    """Each channel's current limits as a step schedule: [[from s, low A, high A], ...].

    low, high: (6, n) A, channel by channel, at the samples t (n,) s; one entry per change
    (the first at t[0]), so a run without a current_limit fault has one entry per channel.
    """
    changed = (low[:, 1:] != low[:, :-1]) | (high[:, 1:] != high[:, :-1])
    out = {}
    for k, c in enumerate(CHANNELS):
        rows = np.concatenate([[0], np.flatnonzero(changed[k]) + 1])
        out[c] = [[float(t[j]), float(low[k, j]), float(high[k, j])] for j in rows]
    return out


def _ms(t: float) -> str:
    return f"{t * 1e3:.4g} ms"


def _pct(fraction: float) -> str:
    return f"{100 * fraction:.0f} %"


def _verdict_reason(s: Mapping[str, Any]) -> str:
    """What the verdict of summary `s` rests on, in words."""
    events = s["events"]
    divergence = [e for e in events if e["kind"] == "divergence"]
    strikes = [e["time_s"] for e in events if e["kind"] == "touchdown"]
    if divergence:
        return f"diverged at {_ms(divergence[0]['time_s'])}: {divergence[0]['detail']}"
    final = f"the last {_pct(FINAL_WINDOW_FRACTION)} of the run"
    if s["verdict"] == "unstable":
        return f"free of the pads but outside ±{_pct(LEVITATED_BAND)} of the gap in {final}"
    if s["verdict"] == "touchdown":
        if strikes:
            return f"on the pads in {final}, last pad strike at {_ms(strikes[-1])}"
        return "never lifted off the pads"
    if s["verdict"] == "saturated":
        fraction = s["saturation_fraction_final"]
        channel = max(fraction, key=lambda c: fraction[c])
        return f"{channel} current at its limit in {_pct(fraction[channel])} of {final}"
    settling = s["settling_time_s"]
    if settling is None:
        return (f"within ±{_pct(LEVITATED_BAND)} of the gap in {final}, never settled to "
                f"±{_pct(SETTLING_BAND)}")
    if settling == 0.0:
        return f"every gap within ±{_pct(SETTLING_BAND)} of nominal throughout"
    return f"every gap within ±{_pct(SETTLING_BAND)} of nominal from {_ms(settling)}"


def _power_loss_outcome(rec: Mapping[str, Any]) -> str:
    """Touchdown, restore, re-lift and resettling of one power_loss record."""
    text = f"power lost at {_ms(rec['time_s'])}: "
    if rec.get("within_outage_from_s") is not None:
        text += f"power already off (outage from {_ms(rec['within_outage_from_s'])}, no new fall)"
    elif rec.get("on_pads_at_loss"):
        text += "the table already on its pads (no fall)"
    elif rec["touchdown_time_s"] is None:
        text += "no touchdown"
    else:
        text += (f"touchdown at {_ms(rec['touchdown_time_s'])} ({_ms(rec['fall_time_s'])} fall, "
                 f"{rec['impact_speed_m_s']:.3g} m/s)")
    if rec["restore_time_s"] is None:
        return text + ", power not restored"
    text += f", power back at {_ms(rec['restore_time_s'])}"
    if rec["relift_time_s"] is not None:
        text += f", lifted off at {_ms(rec['relift_time_s'])}"
    elif rec["touchdown_time_s"] is not None:
        text += ", no re-lift"
    if rec["resettle_time_s"] is not None:
        text += (f", gaps within ±{_pct(SETTLING_BAND)} {_ms(rec['resettle_time_s'])} after the "
                 "restore")
    return text


def _fault_outcome(rec: Mapping[str, Any], events: list[dict[str, Any]],
                   run_end: float, others: list[Mapping[str, Any]]) -> str:
    """A fault record in words, with the first touchdown or divergence at or after its start:
    while it acts, or after its end if no other fault (of `others`) started since or acts
    then (the landing is then another fault's); `run_end`: the run's end (s)."""
    if rec["kind"] == "power_loss":
        return _power_loss_outcome(rec)
    where = f" {','.join(rec['channels'])}" if rec["channels"] else ""
    end = rec["end_s"]
    until = "" if end is None else (f" to {_ms(end)}" if _ms(end) != _ms(rec["time_s"])
                                    else f" for {(end - rec['time_s']) * 1e6:.3g} µs")
    if end is not None and end > run_end:
        until += " (past the run's end)"
    text = f"{rec['kind']}{where} at {_ms(rec['time_s'])}{until}: "
    after = [e for e in events if e["kind"] in ("touchdown", "divergence")
             and e["time_s"] >= rec["time_s"]]
    late = ""
    if after and end is not None and after[0]["time_s"] >= end:
        at = after[0]["time_s"]
        if any(rec["time_s"] < f["time_s"] <= at
               or (f["time_s"] <= at and (f["end_s"] is None or at < f["end_s"]))
               for f in others):
            after = []  # another fault's landing
        late = " (after its end)"
    if not after:
        return text + "no touchdown"
    return text + ("touchdown" if after[0]["kind"] == "touchdown" else "diverged") + \
        f" at {_ms(after[0]['time_s'])}{late}"


def describe(summary: Mapping[str, Any]) -> str:
    """One line: the verdict and what it rests on, then each fault's outcome (times in ms)."""
    parts = [f"{summary['verdict']} ({_verdict_reason(summary)})"]
    faults = [rec for rec in summary.get("faults", []) if rec["kind"] != "power_restore"]
    for rec in faults:
        parts.append(_fault_outcome(rec, summary["events"], summary.get("sim_time_s", math.inf),
                                    [f for f in faults if f is not rec]))
    later = [rec for rec in summary.get("faults_not_reached", [])
             if rec["kind"] != "power_restore"]
    if later:
        parts.append(f"{len(later)} fault{'s' if len(later) > 1 else ''} scheduled at or after "
                     f"the run's end, not reached ({', '.join(rec['kind'] for rec in later)})")
    return "; ".join(parts)
