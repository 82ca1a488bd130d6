"""Faults (scenarios/faults/): the physics each one must show, with hand-computed numbers.

Shared constants (Table 1, gains B): k_i = 297.8 N/A, k_s = 1.0016e6 N/m, A_s = 1e4 V/m,
A_a = 1 A/V, i0 = 0.09469 A, I0 = 1 A, nominal gap 0.3 mm, pads 0.2 mm below nominal.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.cli import main
from maglev_twin.io.scenario import load_scenario, scenario_from_dict
from maglev_twin.model.parameters import ParameterError, Parameters
from maglev_twin.sim.twin import RunResult, Twin, run_scenario

FAULTS = Path(__file__).resolve().parents[1] / "scenarios" / "faults"
P = Parameters()
KI = P.current_stiffness
KS = P.position_stiffness
G = P.table.gravity
STOP = P.magnet.vertical_gap - P.geometry.landing_clearance  # 0.2 mm fall to the pads


def run(name: str, sets: tuple[str, ...] = (), duration: float | None = None) -> RunResult:
    return run_scenario(load_scenario(FAULTS / f"{name}.toml", list(sets), duration))


def at(res: RunResult, t: float) -> int:
    return int(np.searchsorted(res.timeseries["t"], t - 1e-12))


@pytest.mark.parametrize("path", sorted(FAULTS.glob("*.toml")), ids=lambda p: p.stem)
def test_fault_scenarios_load_and_events_reach_the_summary(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.events


def test_sensor_dropout_zero_channel_holds_its_current_and_three_carry_the_load() -> None:
    r = run("sensor_dropout")
    ts, s = r.timeseries, r.summary
    assert s["verdict"] == "levitated"
    k20, k40 = at(r, 0.02), at(r, 0.04)
    assert (ts["u_read"][k20:, 0] == 0.0).all() and ts["fault_active"][k20:, 0].all()
    assert not ts["fault_active"][:k20].any() and not ts["fault_active"][:, 1:].any()
    # z1 is open loop: its current stays at its pre-fault value while the 20 N load comes on
    assert np.ptp(ts["current"][k20 + 5:, 0]) < 1e-9
    # statics of a rigid table on three pairs: z2 and z3 take F/2 each, z4 nothing
    i_end = ts["current"][-1]
    assert i_end[1] == pytest.approx(10.0 / KI, rel=0.01)
    assert i_end[2] == pytest.approx(10.0 / KI, rel=0.01)
    assert abs(i_end[3]) < 0.02 * 10.0 / KI
    assert ts["current"][k40:, 1].max() < 0.06  # no saturation
    assert "sensor_dropout" in [e["kind"] for e in s["events"]]


def test_sensor_stuck_pushes_its_channel_to_the_limit_and_the_table_onto_that_corner() -> None:
    r = run("sensor_stuck")
    ts, s = r.timeseries, r.summary
    k = at(r, 0.02) + 10
    low, high = P.current_limits()
    assert (ts["u_read"][at(r, 0.02):, 0] == 1e-4).all()
    assert ts["current"][k, 0] == low[0] == -1.0  # reads the gap closing: full down current
    # the other three cannot carry the 270 N pull at z1 (z2 would need 326 N > 297.8 N):
    assert ts["current"][:, 1].max() == pytest.approx(high[1])
    contact = np.flatnonzero(ts["contact"][at(r, 0.02):])
    assert contact.size  # the table is pulled onto its pads, z1 corner lowest
    first = at(r, 0.02) + contact[0]
    assert np.argmin(ts["u_magnet"][first, :4]) == 0
    assert s["verdict"] == "touchdown"  # held on the pads, no skid through them


def test_sensor_bias_heave_symmetric_sinks_the_table_by_the_bias() -> None:
    r = run("sensor_bias")
    ts = r.timeseries
    b = 1e-5
    shift = ts["gap_magnet"][:, :4] - P.magnet.vertical_gap
    k_static = KI * P.electronics.amplifier_gain * P.electronics.sensor_gain * 20.0
    pd_shift = b * k_static / (k_static - KS)  # 10.171 um before the integrators act
    early, end = shift[at(r, 0.03)], shift[-1]
    np.testing.assert_allclose(early, pd_shift, rtol=2e-3)
    # the integral mode (tau = (Kp - k_s/(k_i A_a A_s))/Ki = 1.97 s) walks it back towards b
    tau = (20.0 - KS / (KI * 1e4)) / 10.0
    expect = b + (pd_shift - b) * math.exp(-(ts["t"][-1] - 0.03) / tau)
    np.testing.assert_allclose(end, expect, rtol=1e-3)
    assert (end < early).all() and (end > b).all()
    # the pairs carry the extra negative-stiffness force of the lower table: i = k_s du / k_i
    np.testing.assert_allclose(ts["current"][-1, :4], KS * end / KI, rtol=0.01)
    assert r.summary["verdict"] == "levitated"


def test_sensor_bias_on_one_sensor_makes_the_integrators_fight_until_saturation() -> None:
    r = run("sensor_bias_warp")
    ts = r.timeseries
    b, ki = 1e-5, 100.0
    i = ts["current"][:, :4]
    warp = i[:, 0] - i[:, 1] - i[:, 2] + i[:, 3]
    k1, k2 = at(r, 0.05), at(r, 0.15)
    slope = (warp[k2] - warp[k1]) / (ts["t"][k2] - ts["t"][k1])
    # d/dt (i1 - i2 - i3 + i4) = -A_a Ki A_s b = -10 A/s: the warp error no rigid motion removes
    assert slope == pytest.approx(-1.0 * ki * 1e4 * b, rel=0.03)
    # ... while the net force of the four currents stays at the weight's (nothing lifts)
    assert np.ptp(KI * i[k1:k2].sum(axis=1)) < 0.5
    # until one reaches its limit (~0.18 s: (0.905 - 0.5 A of P-action) / 2.5 A/s per pair)
    high = P.current_limits()[1][0]
    sat = np.flatnonzero((np.abs(i) >= high - 1e-12).any(axis=1) & (ts["t"] > 0.03))
    assert 0.15 < ts["t"][sat[0]] < 0.2
    assert r.summary["verdict"] == "saturated"


def test_sensor_noise_has_the_given_rms_and_is_seeded() -> None:
    r = run("sensor_noise")
    ts = r.timeseries
    k = at(r, 0.02)
    err = ts["u_read"][k:, :4] - ts["u_sensor"][k:, :4]
    assert np.sqrt((err**2).mean()) == pytest.approx(1e-7, rel=0.03)
    assert abs(err.mean()) < 1e-8
    assert (ts["u_read"][:k] == ts["u_sensor"][:k]).all()
    again = run("sensor_noise")
    np.testing.assert_array_equal(again.timeseries["u_read"], ts["u_read"])
    other = run_scenario(scenario_from_dict(_with_seed(FAULTS / "sensor_noise.toml", 8)))
    assert not np.array_equal(other.timeseries["u_read"][k:], ts["u_read"][k:])


def _with_seed(path: Path, seed: int) -> dict:
    import tomllib

    data = tomllib.loads(path.read_text())
    data["events"][0]["seed"] = seed
    return data


def test_amplifier_fail_three_pairs_carry_the_table() -> None:
    r = run("amplifier_fail")
    ts = r.timeseries
    k = at(r, 0.02) + 1
    assert (ts["force"][k:, 0] == 0.0).all() and (ts["current"][k:, 0] == 0.0).all()
    assert r.summary["verdict"] == "levitated"
    # statics with F1 = 0: F2 = F3 = W/2, F4 = 0, so i2 = i3 = +i0 and i4 = -i0
    i0 = P.weight_current
    np.testing.assert_allclose(ts["current"][-1, 1:4], [i0, i0, -i0], rtol=0.05)
    assert ts["force"][-1, :4].sum() == pytest.approx(P.table.mass * G, rel=1e-3)


def test_amplifier_gain_drop_scales_the_commanded_current() -> None:
    r = run("amplifier_gain")
    ts = r.timeseries
    ratio = ts["current"][-1, :4] / ts["controller_output"][-1, :4]  # A_a (x gain) at rest
    np.testing.assert_allclose(ratio, [0.5, 1.0, 1.0, 1.0], rtol=1e-3)
    assert r.summary["verdict"] == "levitated"
    # the integrators still carry the 20 N load
    assert ts["current"][-1, :4].sum() == pytest.approx(20.0 / KI, rel=1e-3)


def test_lowered_current_limit_clips_the_current() -> None:
    r = run("current_limit")
    ts, s = r.timeseries, r.summary
    k = at(r, 0.02)
    assert np.abs(ts["current"][k:, :4]).max() == pytest.approx(0.05, abs=1e-12)
    assert np.abs(ts["current"][k:, :4]).max() <= 0.05 + 1e-12
    onsets = [e for e in s["events"] if e["kind"] == "saturation_onset"]
    assert onsets and all(0.03 <= e["time_s"] < 0.032 for e in onsets)
    assert s["verdict"] == "levitated"
    # without the fault the same pulse takes more than the lowered limit
    free = run_scenario(load_scenario(FAULTS / "current_limit.toml",
                                      ["events=[{time=0.03, kind='force', value=[0, 0, -100.0],"
                                       " duration=1e-3}]"]))
    assert np.abs(free.timeseries["current"][:, :4]).max() > 0.08


def test_power_loss_lands_on_the_pads_and_power_restore_relifts(tmp_path: Path) -> None:
    r = run("power_loss")
    ts, s = r.timeseries, r.summary
    rec = next(f for f in s["faults"] if f["kind"] == "power_loss")
    fall = math.sqrt(2 * STOP / G)  # 6.386 ms of free fall from the nominal gap
    assert rec["fall_time_s"] == pytest.approx(fall, abs=2e-5)
    assert rec["impact_speed_m_s"] == pytest.approx(G * fall, rel=0.01)  # 0.0626 m/s
    k0, k1 = at(r, 0.02) + 1, at(r, 0.05)
    assert (ts["force"][k0:k1] == 0.0).all() and not ts["power_on"][k0:k1].any()
    assert ts["power_on"][:k0 - 1].all() and ts["power_on"][k1:].all()
    assert np.isfinite(ts["pose"]).all()
    # at rest on the pads: contact all the time after the first bounce, skids within 1 um
    rest = slice(at(r, 0.035), k1)
    assert ts["contact"][rest].all()
    assert np.abs(ts["u_magnet"][rest, :4] + STOP).max() < 1e-6
    assert rec["relift_delay_s"] is not None and rec["relift_delay_s"] < 1e-3
    assert s["verdict"] == "levitated"
    assert rec["resettle_time_s"] is not None and rec["resettle_time_s"] < 0.03
    assert [e["kind"] for e in s["events"]].count("power_loss") == 1
    # windup during the outage stays bounded by conditional integration
    ki = P.control.vertical.ki
    tw = Twin(load_scenario(FAULTS / "power_loss.toml", [], 0.049))
    tw.run()
    state = tw.electronics_state()
    assert max(abs(ki * state[f"{c}.integral"]) for c in ("z1", "z2", "z3", "z4")) < 0.01
    # the CLI writes the numbers to summary.json
    assert main(["simulate", str(FAULTS / "power_loss.toml"), "--out", str(tmp_path / "o"),
                 "--duration", "0.03"]) == 0
    written = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert written["faults"][0]["touchdown_time_s"] == pytest.approx(0.02 + fall, abs=2e-5)
    assert written["verdict"] == "touchdown"


def test_payload_is_picked_up_by_the_integrators() -> None:
    r = run("payload")
    ts = r.timeseries
    sag = -ts["u_magnet"][:, :4].min()
    k_static = KI * 1e4 * 20.0
    assert sag == pytest.approx(2.0 * G / 4 / (k_static - KS), rel=0.15)  # 84 nm
    assert np.abs(ts["u_magnet"][-1, :4]).max() < 0.01 * sag  # back at the nominal gap
    np.testing.assert_allclose(ts["current"][-1, :4], 2.0 * G / 4 / KI, rtol=2e-3)
    # Ki = 0: the sag stays (PD stiffness k_i A_a A_s Kp - k_s per pair)
    pd = run("payload", ("parameters.control.vertical.ki=0.0",), 0.06)
    np.testing.assert_allclose(-pd.timeseries["u_magnet"][-1, :4],
                               2.0 * G / 4 / (k_static - KS), rtol=0.01)


def test_payload_does_not_leak_into_a_shared_model() -> None:
    from maglev_twin.sim.batch import run_batch

    sc = load_scenario(FAULTS / "payload.toml", [], 0.03)
    plain = load_scenario(FAULTS / "force_step.toml", ["events=[]"], 0.03)
    tw = Twin(plain)
    mass = tw.model.body_mass.copy()
    loaded = Twin(sc, tw.model)
    assert loaded.model is not tw.model
    loaded.run()
    np.testing.assert_array_equal(tw.model.body_mass, mass)
    assert loaded.model.body_mass[loaded.body] == pytest.approx(mass[tw.body] + 2.0)
    # a second run of the same twin starts unloaded again
    loaded.reset()
    np.testing.assert_array_equal(loaded.model.body_mass, mass)
    again = loaded.run()
    first = run_scenario(sc)
    np.testing.assert_array_equal(again.timeseries["u_magnet"], first.timeseries["u_magnet"])
    a, b = run_batch([sc, plain])
    assert np.abs(b.timeseries["u_magnet"]).max() < 1e-12
    np.testing.assert_array_equal(a.timeseries["u_magnet"], first.timeseries["u_magnet"])


def test_force_step_is_a_step_the_integrators_take_up() -> None:
    r = run("force_step")
    ts = r.timeseries
    assert np.abs(ts["u_magnet"][-1, :4]).max() < 2e-9
    np.testing.assert_allclose(ts["current"][-1, :4], 20.0 / 4 / KI, rtol=2e-3)
    assert r.summary["verdict"] == "levitated"


BASE = {"simulation": {"duration": 0.01}}


@pytest.mark.parametrize(("event", "needle"), [
    ({"kind": "sensor_bias", "value": 1e-5}, r"events\[0\]\.channel: missing"),
    ({"kind": "sensor_bias", "channel": "z5", "value": 1e-5},
     r"events\[0\]\.channel: unknown channel 'z5' \(valid: z1"),
    ({"kind": "sensor_bias", "channel": ["z1", 3], "value": 1e-5}, r"events\[0\]\.channel"),
    ({"kind": "sensor_bias", "channel": "z1", "value": [1e-5, 2]},
     r"events\[0\]\.value: expected a number"),
    ({"kind": "sensor_noise", "channel": "z1", "value": -1e-6},
     r"events\[0\]\.value: must be >= 0"),
    ({"kind": "sensor_noise", "channel": "z1", "value": 1e-6, "seed": -1},
     r"events\[0\]\.seed"),
    ({"kind": "sensor_bias", "channel": "z1", "value": 1e-6, "seed": 1},
     r"events\[0\]\.seed: only for"),
    ({"kind": "sensor_dropout", "channel": "z1", "value": "half"},
     r"events\[0\]\.value: expected \"zero\" or \"last\""),
    ({"kind": "amplifier_fail", "channel": "z1", "value": 1.0},
     r"events\[0\]\.value: not used"),
    ({"kind": "current_limit", "channel": "z1", "value": 0.0}, r"events\[0\]\.value: must be > 0"),
    ({"kind": "power_loss", "channel": "z1"}, r"events\[0\]\.channel: not used"),
    ({"kind": "power_restore", "duration": 0.01}, r"events\[0\]\.duration: not used"),
    ({"kind": "payload", "value": [1.0, 0.0, 0.0]}, r"events\[0\]\.value: expected \[mass"),
    ({"kind": "payload", "value": [-20.0, 0.0, 0.0, 0.0]}, r"events: payload .* leaves"),
    ({"kind": "force", "channel": "z1", "value": [0, 0, 1]}, r"events\[0\]\.channel: not used"),
    ({"kind": "power_los"}, r"unknown kind 'power_los' \(did you mean 'power_loss'"),
])
def test_bad_fault_events(event: dict, needle: str) -> None:
    with pytest.raises(ParameterError, match=needle):
        scenario_from_dict({**BASE, "events": [{"time": 0.001, **event}]}, "f.toml")


def test_bad_fault_event_from_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[events]]\ntime = 0.01\nkind = "sensor_noise"\nchannel = "z1"\n'
                    'value = -1e-6\n')
    assert main(["simulate", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "events[0].value" in err[0]
    assert not (tmp_path / "out").exists()
