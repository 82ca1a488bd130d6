"""Overlapping faults of one kind, and off-centre payloads: physics, flags and summary agree
(the rules of sim/faults.fault_state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from maglev_twin.io.scenario import load_scenario
from maglev_twin.sim.faults import S_HOLD, S_NORMAL, S_VALUE, build_schedule
from maglev_twin.sim.summary import describe
from maglev_twin.sim.twin import RunResult, Twin, run_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def run(events: str, duration: float = 0.06, sets: tuple[str, ...] = ()) -> RunResult:
    sc = load_scenario(SCENARIOS / "disturbance.toml", [f"events={events}", *sets],
                       duration=duration)
    return run_scenario(sc)


def between(r: RunResult, a: float, b: float) -> np.ndarray:
    t = r.timeseries["t"]
    return (t >= a - 1e-9) & (t < b - 1e-9)  # [a, b): a fault acts from its start step


def test_two_power_losses_keep_the_power_off_until_the_longer_one_ends() -> None:
    r = run('[{time=0.01,kind="power_loss",duration=0.03},'
            '{time=0.015,kind="power_loss",duration=0.005}]')
    ts, s = r.timeseries, r.summary
    off = between(r, 0.01, 0.04)
    assert not ts["power_on"][off].any() and ts["power_on"][~off].all()
    # physics agrees with the flag: no current and no force while the flag says off
    assert (ts["current"][off] == 0.0).all() and (ts["force"][off] == 0.0).all()
    assert np.abs(ts["current"][between(r, 0.04, 0.045)]).max() > 0.1  # back after 40 ms
    recs = [f for f in s["faults"] if f["kind"] == "power_loss"]
    assert [rec["restore_time_s"] for rec in recs] == pytest.approx([0.04, 0.04])
    assert all(rec["relift_time_s"] > 0.04 for rec in recs)
    assert recs[0]["relift_delay_s"] > 0.0
    restores = [e["time_s"] for e in s["events"] if e["kind"] == "power_restore"]
    assert restores == pytest.approx([0.04])  # not at 20 ms, when the inner loss ends
    # the table falls once, from 10 ms (sqrt(2 x 0.2 mm / g) = 6.39 ms); the loss nested at
    # 15 ms starts no fall of its own (it had reported a "1.39 ms fall" to the same touchdown)
    outer, inner = recs
    assert outer["fall_time_s"] == pytest.approx(6.39e-3, abs=0.05e-3)
    assert outer["within_outage_from_s"] is None and inner["within_outage_from_s"] == 0.01
    assert inner["touchdown_time_s"] is None and inner["fall_time_s"] is None
    assert "power lost at 15 ms: power already off (outage from 10 ms, no new fall)" in \
        describe(s)


def test_power_restore_ends_every_earlier_loss() -> None:
    r = run('[{time=0.01,kind="power_loss"},{time=0.015,kind="power_loss"},'
            '{time=0.02,kind="power_restore"}]', duration=0.04)
    ts = r.timeseries
    assert not ts["power_on"][between(r, 0.01, 0.02)].any()
    assert ts["power_on"][between(r, 0.02, 0.04)].all()


def test_what_follows_a_restore_belongs_to_the_next_outage_not_the_last() -> None:
    """Loss at 10 ms, restore at 15 ms, loss at 20-30 ms: the magnets catch the table before
    the pads (no contact in 10-20 ms), so the first loss has no touchdown; the touchdown at
    27.6 ms is the second loss's (it was reported as both)."""
    r = run('[{time=0.01,kind="power_loss"},{time=0.015,kind="power_restore"},'
            '{time=0.02,kind="power_loss",duration=0.01}]')
    ts = r.timeseries
    assert not ts["contact"][between(r, 0.01, 0.02)].any()
    first, second = (f for f in r.summary["faults"] if f["kind"] == "power_loss")
    assert first["touchdown_time_s"] is None and first["relift_time_s"] is None
    assert first["restore_time_s"] == pytest.approx(0.015)
    touch = float(ts["t"][np.flatnonzero(ts["contact"])[0]])
    assert second["touchdown_time_s"] == pytest.approx(touch) and 0.02 < touch < 0.03
    assert second["fall_time_s"] == pytest.approx(touch - 0.02)
    assert second["restore_time_s"] == pytest.approx(0.03) and second["relift_time_s"] > 0.03
    text = describe(r.summary)
    assert "power lost at 10 ms: no touchdown, power back at 15 ms;" in text


def test_a_loss_that_starts_as_another_ends_continues_its_outage() -> None:
    """Losses at 10-20 ms and 20-30 ms: the power never comes on at 20 ms, so the second is
    part of the first's outage (no new fall, restore at 30 ms); it was reported as a 0 ms
    fall onto the pads the table had been on since 16 ms."""
    r = run('[{time=0.01,kind="power_loss",duration=0.01},'
            '{time=0.02,kind="power_loss",duration=0.01}]')
    assert not r.timeseries["power_on"][between(r, 0.01, 0.03)].any()
    first, second = (f for f in r.summary["faults"] if f["kind"] == "power_loss")
    assert 0.01 < first["touchdown_time_s"] < 0.02
    assert first["restore_time_s"] == second["restore_time_s"] == pytest.approx(0.03)
    assert second["within_outage_from_s"] == pytest.approx(0.01)
    assert second["touchdown_time_s"] is None and second["fall_time_s"] is None
    assert "power lost at 20 ms: power already off (outage from 10 ms" in describe(r.summary)


def test_a_restore_ends_a_loss_that_has_a_duration() -> None:
    """A 30 ms loss at 10 ms cut short by a power_restore at 15 ms ends at 15 ms (its record
    said 40 ms, so a loss at 30 ms counted as nested and nobody reported the touchdown at
    36.4 ms)."""
    r = run('[{time=0.01,kind="power_loss",duration=0.03},{time=0.015,kind="power_restore"},'
            '{time=0.03,kind="power_loss",duration=0.01}]')
    first, second = (f for f in r.summary["faults"] if f["kind"] == "power_loss")
    assert first["end_s"] == pytest.approx(0.015) and first["touchdown_time_s"] is None
    assert second["within_outage_from_s"] is None
    touch = float(r.timeseries["t"][np.flatnonzero(r.timeseries["contact"])[0]])
    assert second["touchdown_time_s"] == pytest.approx(touch) and 0.03 < touch < 0.04
    ends = [(e["time_s"], e["detail"]) for e in r.summary["events"]
            if e["kind"] == "power_restore"]  # the 15 ms restore is listed once, as itself
    assert ends == [(0.015, "power restored"), (pytest.approx(0.04), "power_loss ends")]


def test_a_loss_that_finds_the_table_on_its_pads_has_no_fall() -> None:
    """Power back at 16.2 ms, the table lands at 16.4 ms anyway, the power goes again at
    16.5 ms: the second loss finds the table on its pads (it reported a 0 ms fall)."""
    r = run('[{time=0.01,kind="power_loss",duration=0.0062},'
            '{time=0.0165,kind="power_loss",duration=0.01}]')
    ts = r.timeseries
    at = int(np.searchsorted(ts["t"], 0.0165 - 1e-9))
    assert ts["contact"][at]
    first, second = (f for f in r.summary["faults"] if f["kind"] == "power_loss")
    assert 0.0162 < first["touchdown_time_s"] < 0.0165 and first["relift_time_s"] is None
    assert not first["on_pads_at_loss"] and second["on_pads_at_loss"]
    assert second["touchdown_time_s"] is None and second["fall_time_s"] is None
    assert second["relift_time_s"] > 0.0265
    assert "power lost at 16.5 ms: the table already on its pads (no fall)" in describe(
        r.summary)


def test_overlapping_amplifier_fails_keep_the_pair_dead_and_flagged() -> None:
    r = run('[{time=0.01,kind="amplifier_fail",channel="z1",duration=0.03},'
            '{time=0.015,kind="amplifier_fail",channel="z1",duration=0.005}]')
    ts = r.timeseries
    dead = between(r, 0.01, 0.04)
    assert (ts["current"][dead, 0] == 0.0).all() and (ts["force"][dead, 0] == 0.0).all()
    assert ts["fault_active"][dead, 0].all() and not ts["fault_active"][~dead, 0].any()
    assert r.summary["verdict"] == "levitated"
    cleared = [e["time_s"] for e in r.summary["events"] if e["kind"] == "fault_cleared"]
    assert cleared == pytest.approx([0.04])
    ends = [e for e in r.summary["events"] if e["kind"] == "fault_ends"]  # the inner end
    assert [e["time_s"] for e in ends] == pytest.approx([0.02])
    assert ends[0]["detail"] == "amplifier_fail ends; another amplifier_fail still in force"


def test_a_gain_that_changes_back_inside_a_longer_fault_is_an_event() -> None:
    """amplifier_gain x0.5 over 10-30 ms and another x0.5 over 15-20 ms: the gain goes 0.5,
    0.25, 0.5; its change at 20 ms has an events entry (there was none)."""
    r = run('[{time=0.01,kind="amplifier_gain",channel="z1",value=0.5,duration=0.02},'
            '{time=0.015,kind="amplifier_gain",channel="z1",value=0.5,duration=0.005}]')
    events = [(e["time_s"], e["kind"]) for e in r.summary["events"]
              if e["kind"] in ("fault_ends", "fault_cleared")]
    assert events == [(pytest.approx(0.02), "fault_ends"), (pytest.approx(0.03), "fault_cleared")]


def test_faults_after_the_end_of_the_run_are_not_reported_as_outcomes() -> None:
    """An amplifier_fail at the run's last instant and a power_loss after it never act: they
    are under faults_not_reached, not in faults (whose records and the summary line said
    "power lost at 500 ms: no touchdown, power not restored")."""
    r = run('[{time=0.0,kind="sensor_stuck",channel="z1"},'
            '{time=0.04,kind="amplifier_fail",channel="z2"},{time=0.5,kind="power_loss"}]',
            duration=0.04)
    assert r.timeseries["power_on"].all() and not r.timeseries["fault_active"][:, 1].any()
    assert [f["kind"] for f in r.summary["faults"]] == ["sensor_stuck"]
    assert [(f["kind"], f["time_s"]) for f in r.summary["faults_not_reached"]] == [
        ("amplifier_fail", 0.04), ("power_loss", 0.5)]
    text = describe(r.summary)
    assert "power lost" not in text and "2 faults scheduled at or after the run's end" in text
    assert all(e["time_s"] < 0.04 for e in r.summary["events"])


def test_a_shorter_dropout_inside_a_stuck_sensor_gives_the_stuck_reading_back() -> None:
    r = run('[{time=0.01,kind="sensor_stuck",channel="z1",value=2e-5},'
            '{time=0.015,kind="sensor_dropout",channel="z1",duration=0.005}]', duration=0.03)
    ts = r.timeseries
    read = ts["u_read"][:, 0]
    assert np.all(read[between(r, 0.01, 0.015)] == 2e-5)
    assert np.all(read[between(r, 0.015, 0.02)] == 0.0)  # the dropout, started later, decides
    assert np.all(read[between(r, 0.02, 0.03)] == 2e-5)  # and the stuck sensor is back
    assert ts["fault_active"][between(r, 0.01, 0.03), 0].all()


def test_a_holding_sensor_reports_the_reading_of_its_own_start() -> None:
    """stuck-at-last from 10 ms, a dropout-to-zero 15-20 ms: after the dropout the sensor holds
    the 10 ms reading again, not the dropout's zero."""
    r = run('[{time=0.005,kind="force",value=[0,0,40],duration=0.02},'
            '{time=0.01,kind="sensor_stuck",channel="z1"},'
            '{time=0.015,kind="sensor_dropout",channel="z1",duration=0.005}]', duration=0.03)
    read = r.timeseries["u_read"][:, 0]
    held = read[between(r, 0.01, 0.015)]
    assert held[0] != 0.0 and np.all(held == held[0])
    assert np.all(read[between(r, 0.02, 0.03)] == held[0])


def test_schedule_rules_for_gains_limits_and_biases() -> None:
    sc = load_scenario(SCENARIOS / "disturbance.toml", [
        'events=[{time=0.01,kind="amplifier_gain",channel="z1",value=0.5},'
        '{time=0.02,kind="amplifier_gain",channel="z1",value=0.5,duration=0.01},'
        '{time=0.01,kind="current_limit",channel="z2",value=0.5},'
        '{time=0.02,kind="current_limit",channel="z2",value=0.2,duration=0.01},'
        '{time=0.01,kind="sensor_bias",channel="z3",value=1e-5},'
        '{time=0.02,kind="sensor_bias",channel="z3",value=2e-5,duration=0.01}]'],
        duration=0.05)
    tw = Twin(sc)
    s = build_schedule(sc.events, sc.params, sc.simulation.timestep, sc.simulation.steps,
                       tw.model, tw.body)
    j = s.index_at(np.array([0, 7500, 12500, 20000]))  # 0, 15, 25, 40 ms
    gains = np.array([s.amp_variants[v][0] for v in s.amp_variant[j]])
    assert gains == pytest.approx([1.0, 0.5, 0.25, 0.5])  # factors multiply
    assert s.high[j, 1] == pytest.approx([tw.params.current_limits()[1][1], 0.5, 0.2, 0.5])
    assert s.sensor_bias[j, 2] == pytest.approx([0.0, 1e-5, 3e-5, 1e-5])  # biases add
    assert (s.sensor_mode[j] == S_NORMAL).all() and S_HOLD != S_VALUE


def test_off_centre_payload_is_carried_by_the_pairs_near_it() -> None:
    """1 kg at x = +5 cm (issue 11: it crashed MuJoCo, 'compiled as simple'): the front pairs
    (x = +a: z1, z3) take the extra weight; by statics the front/back split of the extra
    m g is (a + x)/(2a) : (a - x)/(2a), here more than all of it at the front."""
    sc = load_scenario(SCENARIOS / "faults" / "payload.toml",
                       ['events=[{time=0.02,kind="payload",value=[1.0,0.05,0,0]}]'],
                       duration=0.4)
    r = run_scenario(sc)
    assert r.summary["verdict"] == "levitated"
    f = r.timeseries["force"][-1]
    weight = sc.params.table.mass * sc.params.table.gravity
    extra_front = f[0] + f[2] - weight / 2
    extra_back = f[1] + f[3] - weight / 2
    a, x, mg = sc.params.geometry.a, 0.05, 1.0 * sc.params.table.gravity
    assert extra_front == pytest.approx(mg * (a + x) / (2 * a), rel=0.02)
    assert extra_back == pytest.approx(mg * (a - x) / (2 * a), rel=0.02)


def test_a_touchdown_after_a_fault_ended_is_said_to_come_after_its_end() -> None:
    """z1 fails 10-20 ms, all vertical pairs from 15 ms: the table lands at 21.4 ms, after
    the z1 fault ended and while the vertical fail acts, so it is the vertical fail's (it
    read as the z1 fault's, and as a 2 µs dropout's at 20 ms); the dropout reads "for 2 µs"
    (it read "at 20 ms to 20 ms")."""
    r = run('[{time=0.01,kind="amplifier_fail",channel="z1",duration=0.01},'
            '{time=0.015,kind="amplifier_fail",channel="vertical"},'
            '{time=0.02,kind="sensor_dropout",channel="z3",duration=2e-6}]', duration=0.04)
    touch = next(e["time_s"] for e in r.summary["events"] if e["kind"] == "touchdown")
    assert 0.02 < touch < 0.025
    text = describe(r.summary)
    assert "amplifier_fail z1 at 10 ms to 20 ms: no touchdown;" in text
    assert f"amplifier_fail z1,z2,z3,z4 at 15 ms: touchdown at {touch * 1e3:.4g} ms;" in text
    assert "sensor_dropout z3 at 20 ms for 2 µs: no touchdown" in text


def _ends(r: RunResult) -> list[tuple[float, str]]:
    return [(round(e["time_s"], 6), e["kind"]) for e in r.summary["events"]
            if e["kind"] in ("fault_ends", "fault_cleared", "power_restore")]


def test_end_entries_are_the_ones_that_happened_once_each() -> None:
    """A loss whose end is the run's end has no end entry (the restore step never ran; it
    read "the power stays off (another loss)"); a loss a power_restore ends has that event's
    entry only (there were two); same-time twins on one channel and overlapping payloads end
    with fault_ends while the other keeps the effect (they read fault_cleared)."""
    r = run('[{time=0.02,kind="power_loss",duration=0.01}]', duration=0.03)
    assert _ends(r) == []
    rec = r.summary["faults"][0]
    assert rec["restore_time_s"] is None
    r = run('[{time=0.005,kind="power_loss",duration=0.03},{time=0.04,kind="power_loss"},'
            '{time=0.05,kind="power_restore"}]')
    assert _ends(r) == [(0.035, "power_restore"), (0.05, "power_restore")]
    r = run('[{time=0.002,kind="amplifier_fail",channel="z1",duration=1e-3},'
            '{time=0.002,kind="amplifier_fail",channel="z1",duration=3e-3},'
            '{time=0.002,kind="payload",value=[0.5,0.0,0.0,0.0],duration=4e-3},'
            '{time=0.003,kind="payload",value=[0.5,0.0,0.0,0.0],duration=1e-3}]', duration=0.01)
    assert _ends(r) == [(0.003, "fault_ends"), (0.004, "fault_ends"), (0.005, "fault_cleared"),
                        (0.006, "fault_cleared")]


def test_a_loss_at_the_start_on_the_pads_reports_its_lift_off() -> None:
    """A 5 ms power loss from t = 0 of a lift-off: the table is on its pads, so no fall, and
    the lift-off after the restore is its re-lift (contact on the first logged rows left it
    out)."""
    sc = load_scenario(SCENARIOS / "liftoff.toml",
                       ['events=[{time=0.0,kind="power_loss",duration=5e-3}]'], duration=0.03)
    r = run_scenario(sc)
    rec = r.summary["faults"][0]
    assert rec["on_pads_at_loss"] and rec["fall_time_s"] is None
    free = r.timeseries["t"][np.flatnonzero(~r.timeseries["contact"])[0]]
    assert rec["relift_time_s"] == pytest.approx(free) and 0.005 <= free < 0.006


def test_a_touchdown_is_not_pinned_on_a_fault_a_later_one_followed() -> None:
    """A 4 µs amplifier_fail and a 2 ms sensor_bias, then a power loss at 20 ms that lands the
    table: the landing is the loss's, not theirs (each read "touchdown ... (after its
    end)")."""
    r = run('[{time=0.01,kind="amplifier_fail",channel="z1",duration=4e-6},'
            '{time=0.0113,kind="sensor_bias",channel="z2",value=1e-6,duration=2e-3},'
            '{time=0.02,kind="power_loss",duration=0.01}]', duration=0.04)
    text = describe(r.summary)
    assert "amplifier_fail z1 at 10 ms for 4 µs: no touchdown;" in text
    assert "sensor_bias z2 at 11.3 ms to 13.3 ms: no touchdown;" in text
    assert "power lost at 20 ms: touchdown at" in text
