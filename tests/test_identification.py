"""Calibration (`maglev-twin identify`): twin data from perturbed parameters, fitted back.

The "measured" data are twin runs of perturbed parameters with the sensor_noise fault (0.1 µm
RMS, white per physics step, on every channel); the fit runs the twin without the noise, and
the twin with the stated noise at fresh seeds for the weights, the screening and the
covariance. The perturbations are the issue's: mass +10 %, T_a +20 %, T_s -15 %, delta = 5 mm,
the z1 sensor's gain -5 %. Each experiment calibrates what it excites: the lift-off the mass,
the lags and the sensor gain (delta hardly touches it), the disturbance loads delta
(roll-lateral coupling) and not the mass or the lags.

Seeds: the suite runs one representative noise seed per experiment. The coverage of the
intervals is measured offline over 24 seeds (scripts/ident_sweep.py; README "Calibration"),
and in this file by a cheap synthetic model over 200 seeds.
"""

import json

import numpy as np
import pytest

from maglev_twin.cli.app import main
from maglev_twin.io.measurements import FrequencyData, TimeSeriesData, read_measurement
from maglev_twin.io.scenario import scenario_from_dict, set_dotted
from maglev_twin.model.parameters import CHANNELS, ParameterError
from maglev_twin.sim.calibration import (
    calibrate,
    fit_keys,
    predicted_currents,
    sensitivity,
    time_signals,
)
from maglev_twin.sim.twin import run_scenario, write_run

M0, TA0, TS0 = 11.49855, 6.3e-5, 3.1e-5
TRUE = {"table.mass": 1.1 * M0, "electronics.amplifier_time_constant": 1.2 * TA0,
        "electronics.sensor_time_constant": 0.85 * TS0, "geometry.delta": 5e-3,
        "electronics.sensor_scale.z1": 0.95}
NOISE = {"time": 0.0, "kind": "sensor_noise", "channel": "all", "value": 1e-7, "seed": 3}


def nested(values: dict[str, float]) -> dict:
    """{'a.b': v} -> {'a': {'b': v}}."""
    out: dict = {}
    for key, v in values.items():
        set_dotted(out, key.split("."), v)
    return out


def scenario(params: dict[str, float], events: list[dict], duration: float, **initial):
    return scenario_from_dict({"simulation": {"duration": duration, "log_interval": 5},
                               "parameters": nested(params), "events": events,
                               "initial": initial})


def measured(sc, families=("gap", "vs", "i"), pose: bool = False) -> TimeSeriesData:
    ts = run_scenario(sc).timeseries
    sig = time_signals(ts, ts["t"])
    keep = {s: y for s, y in sig.items() if s.split("_")[0] in families or (pose and "_" not in s)}
    return TimeSeriesData(ts["t"], keep, "twin data")


def check_recovered(cal, keys, width: dict[str, float]) -> None:
    """Each true value inside its 95 % interval; half-widths within `width` (relative, or
    absolute for delta)."""
    for key in keys:
        e = cal.estimates[key]
        assert e.identifiable and e.ci95 is not None, (key, e)
        assert e.ci95[0] <= TRUE[key] <= e.ci95[1], (key, TRUE[key], e)
        half = e.ci95[1] - e.value
        limit = width[key] * (1.0 if key == "geometry.delta" else abs(e.value))
        assert half <= limit, (key, half, limit)
    assert not cal.identification.not_identifiable


def test_liftoff_recovers_mass_lags_and_sensor_gain():
    """An 8 ms lift-off, seed 1 (over seeds 1-32 the intervals covered the truth 31, 32, 31
    and 30 times, spread/stderr 0.92-1.18; seeds 11, 22 and 28 have misses; README). The
    currents are predicted from the measured sensor voltages, which gives T_a to +-0.6 %."""
    keys = ["table.mass", "electronics.amplifier_time_constant",
            "electronics.sensor_time_constant", "electronics.sensor_scale.z1"]
    noise = {**NOISE, "seed": 1}
    data = measured(scenario(TRUE, [noise], 0.008, on_pads=True))
    start = scenario({"geometry.delta": 5e-3}, [noise], 0.008, on_pads=True)
    cal = calibrate(start, data, keys, noise_runs=12)
    check_recovered(cal, keys, dict.fromkeys(keys, 0.02))
    ident = cal.identification
    assert ident.covariance == "noise simulation" and ident.noise_runs == 24
    # the fit explains the data down to the noise: the gap residual is the 0.1 µm reading noise
    assert ident.residual_rms["gap_z1"] == pytest.approx(1e-7, rel=0.15)
    # the currents' residual is what the 10 µs samples of v_s miss, not the loop's response
    # to the noise (0.06-0.09 A RMS)
    assert ident.residual_rms["i_z1"] < 0.03


DISTURBANCE = [{"time": 0.001, "kind": "torque", "value": [5.0, 5.0, 0.0], "duration": 1e-3},
               {"time": 0.006, "kind": "force", "value": [0.0, 50.0, 0.0], "duration": 1e-3}]
"""The roll and lateral impulses of disturbance.toml, 5 ms apart."""


def test_disturbance_gives_delta_and_refuses_mass_and_lags():
    """The disturbance record (pose measured; without it delta is known to about +-3.5 mm),
    seed 4. The twin with the stated noise predicts +-21 % for the mass and +-32 % for T_s
    from it: they are held at their start values (here a lift-off's), reported, and the
    suggestion says what would determine them. T_a, from the currents predicted from the
    sensor voltages, lies at the 10 % line (9 % or 10-13 %: the weights chosen for the record
    change with the kernel's round-off): either fitted with an interval that covers it, or
    held and reported as poorly determined. delta is fitted."""
    noise = {**NOISE, "seed": 4}
    data = measured(scenario(TRUE, [*DISTURBANCE, noise], 0.012), pose=True)
    known = {k: v for k, v in TRUE.items() if k != "geometry.delta"}  # from the lift-off
    lags = ["table.mass", "electronics.amplifier_time_constant",
            "electronics.sensor_time_constant"]
    cal = calibrate(scenario(known, [*DISTURBANCE, noise], 0.012), data,
                    ["geometry.delta", *lags], noise_runs=12)
    ident = cal.identification
    ta = "electronics.amplifier_time_constant"
    held_keys = sorted(k for k in lags if k != ta)
    assert [g for g in sorted(ident.not_identifiable) if g != [ta]] == [[k] for k in held_keys]
    for key in held_keys:
        held = cal.estimates[key]
        assert held.value == known[key] and held.stderr is None and not held.identifiable
    texts = {t.split(" ")[0]: t for t in ident.suggestions}
    for key in held_keys:
        assert "not determined by these data" in texts[key] and "lift-off" in texts[key]
    lag = cal.estimates[ta]
    if lag.identifiable:
        assert lag.ci95[0] <= TRUE[ta] <= lag.ci95[1], lag
        assert lag.ci95[1] - lag.value <= 0.1 * TRUE[ta]
    else:
        assert [ta] in ident.not_identifiable and "poorly determined" in texts[ta]
    e = cal.estimates["geometry.delta"]
    assert e.identifiable and e.ci95[0] <= TRUE["geometry.delta"] <= e.ci95[1], e
    assert e.ci95[1] - e.value <= 0.5e-3


def test_noise_simulated_covariance_covers_the_truth():
    """identify's noise-simulation covariance on a model with a known answer: y = a u + b v
    with strongly coloured noise (AR(1), pole 0.97, the way the loop colours the sensor noise)
    whose mean is not zero (0.003 u: the noise-free model is not the mean response, as where
    the noisy current meets its limit). Over 80 records the 95 % intervals cover a and b
    about 95 % of the time (at least 70 of 80: 3 standard deviations of a binomial at 0.95),
    the estimates are unbiased and the reported standard error is their spread."""
    from scipy.signal import lfilter

    from maglev_twin.analysis.identification import FitKey, identify

    t = np.linspace(0.0, 1.0, 400)
    u, v = np.sin(7 * t), np.exp(-3 * t)
    truth = np.array([1.0, 0.5])
    records, runs = 80, 32
    w = np.random.default_rng(0).standard_normal((records * (2 * runs + 1), t.size))
    bank = lfilter([0.005], [1.0, -0.97], w, axis=1) + 0.003 * u  # one noise per row

    def model(vectors):
        return [{"gap_a": x[0] * u + x[1] * v} for x in vectors]

    keys = [FitKey("a", 0.8, 0.0, 10.0), FitKey("b", 0.6, 0.0, 10.0)]
    est, se, inside = [], [], []
    for rec in range(records):
        data = {"gap_a": truth[0] * u + truth[1] * v + bank[rec]}

        def noisy(x, realisations, first=records + 2 * runs * rec):  # this record's own
            return [{"gap_a": bank[first + j]} for j in realisations]  # data - prediction

        r = identify(model, data, keys, noise_model=noisy, noise_runs=runs)
        e = [r.estimates[k.key] for k in keys]
        est.append([x.value for x in e])
        se.append([x.stderr for x in e])
        inside.append([x.ci95[0] <= tv <= x.ci95[1] for x, tv in zip(e, truth, strict=True)])
    est, se = np.array(est), np.array(se)
    assert np.all(np.sum(inside, axis=0) >= 70), np.sum(inside, axis=0)
    spread = est.std(axis=0, ddof=1)
    assert np.all(np.abs(est.mean(axis=0) - truth) < 3 * spread / np.sqrt(records))
    assert np.all(np.abs(se.mean(axis=0) / spread - 1) < 0.25), se.mean(axis=0) / spread


def test_sensor_and_amplifier_gain_are_reported_as_a_product_from_gaps_alone():
    heave = [{"time": 0.0005, "kind": "force", "value": [0.0, 0.0, 100.0], "duration": 1e-3}]
    data = measured(scenario({"electronics.sensor_gain": 1.05e4}, [*heave, NOISE], 0.004),
                    families=("gap",))
    keys = ["electronics.sensor_gain", "electronics.amplifier_gain"]
    cal = calibrate(scenario({}, [*heave, NOISE], 0.004), data, keys)
    ident = cal.identification
    assert ident.not_identifiable == [keys]
    held = cal.estimates["electronics.amplifier_gain"]
    assert held.value == 1.0 and held.stderr is None and held.ci95 is None
    lumped = cal.estimates["electronics.sensor_gain"]  # carries the product A_s A_a
    assert not lumped.identifiable and lumped.ci95[0] <= 1.05e4 <= lumped.ci95[1]
    assert "vs_*" in ident.suggestions[0]  # the sensor voltage separates them
    assert ident.as_dict()["not_identifiable"] == [keys]


def test_frequency_response_fit_from_csv(tmp_path):
    truth = scenario(TRUE, [], 0.01)
    f = np.geomspace(50.0, 2e4, 40)
    s = sensitivity(truth, f)
    rng = np.random.default_rng(1)
    noisy = {k: v + 2e-3 * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
             for k, v in s.items()}
    path = tmp_path / "s.csv"
    cols = ["frequency_hz"] + [f"{c}_{p}" for c in CHANNELS for p in ("re", "im")]
    rows = [[f[k]] + [x for c in CHANNELS for x in (noisy[f"S_{c}"][k].real,
                                                       noisy[f"S_{c}"][k].imag)]
            for k in range(f.size)]
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(f"{x:.17g}" for x in r)
                                                       for r in rows) + "\n")
    data = read_measurement(path)
    assert isinstance(data, FrequencyData) and set(data.s) == {f"S_{c}" for c in CHANNELS}
    keys = ["table.mass", "electronics.amplifier_time_constant",
            "electronics.sensor_time_constant"]
    start = scenario({k: v for k, v in TRUE.items() if k not in keys}, [], 0.01)
    cal = calibrate(start, data, keys)
    for key in keys:
        e = cal.estimates[key]
        assert e.ci95[0] <= TRUE[key] <= e.ci95[1], (key, e)
        assert e.ci95[1] - e.value < 0.02 * e.value
    # the residual is the added noise: 2e-3 RMS in each of the real and imaginary parts
    assert cal.identification.residual_rms["S_z1"] == pytest.approx(2e-3, rel=0.25)


BAD_CSV = [
    ("t,gap_z7\n0,1\n", "unknown column 'gap_z7' (did you mean 'gap_z"),
    ("t,gap_z1\n0,1\n1e-5,x\n2e-5,1\n", "column 'gap_z1', row 3: not a number: 'x'"),
    ("t,gap_z1\n0,1\n0,1\n1e-5,1\n", "column 't' must increase"),
    ("time,gap_z1\n0,1\n", "the first column must be 't'"),
    ("t,gap_z1\n0,1\n", "1 samples, at least 3 needed"),
    ("frequency_hz,z1_re\n1,1\n2,1\n3,1\n", "column 'z1_re' needs 'z1_im'"),
    ("t,gap_z1\n0,1e-4\n1e-5,1e300\n2e-5,1e-4\n", "column 'gap_z1': 1e+300 at row 3 is beyond"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_CSV)
def test_bad_measurement_is_one_line_naming_file_and_column(tmp_path, text, needle):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(ParameterError) as err:
        read_measurement(path)
    message = str(err.value)
    assert message.startswith(str(path)) and needle in message and "\n" not in message


def test_bad_fit_key_and_npz(tmp_path):
    sc = scenario({}, [], 0.01)
    with pytest.raises(ParameterError, match=r"^--fit table\.mas: not a numeric parameter key"):
        fit_keys(sc, ["table.mas"])
    assert fit_keys(sc, ["parameters.control.channels.z3.kp"])[0].start == 20.0
    np.savez(tmp_path / "x.npz", gap_read=np.zeros((3, 6)))
    with pytest.raises(ParameterError, match="needs 't'"):
        read_measurement(tmp_path / "x.npz")
    # the sensitivity measurement's .npz
    f = np.array([10.0, 100.0, 1000.0])
    np.savez(tmp_path / "s.npz", frequency_hz=f, channels=np.array(["z1", "y2"]),
             s_measured=np.ones((2, 3)) * (1 + 0.5j), s_analytic=np.ones((2, 3)),
             coherence=np.ones((2, 3)))
    data = read_measurement(tmp_path / "s.npz")
    assert isinstance(data, FrequencyData) and list(data.s) == ["S_z1", "S_y2"]
    assert data.s["S_y2"][2] == 1 + 0.5j


def test_cli_identify_on_a_simulate_timeseries(tmp_path, capsys):
    """One CLI run on a `simulate` folder: JSON fields, the files, the recording."""
    toml = tmp_path / "lift.toml"
    toml.write_text("[simulation]\nduration = 0.006\n[initial]\non_pads = true\n"
                    "[[events]]\ntime = 0.0\nkind = 'sensor_noise'\nchannel = 'all'\n"
                    "value = 1e-7\n")
    truth = scenario({"table.mass": 12.0}, [NOISE], 0.006, on_pads=True)
    write_run(run_scenario(truth), tmp_path / "run")
    out, rrd = tmp_path / "id", tmp_path / "id.rrd"
    assert main(["identify", str(tmp_path / "run" / "timeseries.npz"), "--scenario", str(toml),
                 "--fit", "table.mass", "--signals", "gap_*", "vs_*", "--out", str(out),
                 "--rrd", str(rrd), "--json", "--quiet", "--noise-runs", "6"]) == 0
    report = json.loads(capsys.readouterr().out)
    e = report["estimates"]["table.mass"]
    # the lift-off gives the mass to about 1e-4 of its value
    assert e["value"] == pytest.approx(12.0, rel=1e-3) and 0 < e["stderr"] < 1e-2
    assert e["ci95"][0] < e["value"] < e["ci95"][1]
    assert report["not_identifiable"] == []
    assert report["covariance"] == "noise simulation" and report["noise_runs"] == 12
    assert set(report["residual_rms"]) == {f"{f}_{c}" for f in ("gap", "vs") for c in CHANNELS}
    assert report["calibrated_scenario"] == str(out / "calibrated.toml")
    calibrated = scenario_from_dict(__import__("tomllib").loads(
        (out / "calibrated.toml").read_text()))
    assert calibrated.params.table.mass == pytest.approx(e["value"])
    assert (out / "comparison.png").stat().st_size > 10_000
    import rerun.chunk as rc  # the recording read back: measured beside calibrated, same panels

    paths = {chunk.entity_path for chunk in rc.RrdReader(rrd).store().stream()}
    measured = {p for p in paths if p.endswith("/measured")}
    assert {"/signals/gap_sensor/measured", "/signals/sensor_voltage/measured"} <= measured, \
        sorted(measured)
    assert all(p.removesuffix("/measured") in paths for p in measured)
    assert json.loads((out / "identification.json").read_text())["estimates"] == \
        report["estimates"]


def test_round_off_signals_do_not_carry_the_weights():
    """A noise-free vertical lift-off holds rotations and lateral voltages of round-off size
    (1e-23); their sigma is floored by their family and by RESOLUTION, so a fit is carried by
    the signals that hold the physics (the mass of such a record was fitted as its start)."""
    from maglev_twin.analysis.identification import RESOLUTION, signal_sigmas

    t = np.linspace(0.0, 1.0, 200)
    ramp = 1.0 + t  # straight: its first differences have no scatter (noise_level 0)
    measured = {"gap_z1": 1e-4 * ramp, "vs_z1": ramp, "vs_y1": 1e-23 * ramp,
                "alpha": 4e-23 * ramp, "z": 1e-4 * ramp}
    pred = {k: v * (1 + 1e-3) for k, v in measured.items()}
    s = signal_sigmas(pred, measured)
    rms = float(np.sqrt(np.mean(ramp**2)))
    assert s["alpha"] == RESOLUTION["rotation"]  # the whole family is round-off
    assert s["vs_y1"] == pytest.approx(1e-4 * rms)  # its family's floor
    assert s["vs_z1"] == pytest.approx(1e-3 * rms)  # its misfit
    assert s["gap_z1"] == pytest.approx(1e-7 * rms)


def test_sensor_offset_sinks_the_table_by_the_pd_ratio():
    """electronics.sensor_offset: each sensor reads u + b (the reading of a sensor_bias fault
    in force before the start: the electronics start settled to it). With b = 10 µm on the four
    vertical sensors and PD action alone the table sinks by b K/(K - k_s), K = k_i A_a A_s K_p
    per pair (hand computation; README's 10.171 µm)."""
    from maglev_twin import Parameters

    b = 1e-5
    params = {"control.vertical.ki": 0.0, **{f"electronics.sensor_offset.z{k}": b
                                             for k in range(1, 5)}}
    ts = run_scenario(scenario(params, [], 0.01)).timeseries
    p = Parameters()
    k = p.current_stiffness * p.electronics.amplifier_gain * p.electronics.sensor_gain * 20.0
    sink = b * k / (k - p.position_stiffness)
    shift = ts["gap_magnet"][-1, :4] - p.magnet.vertical_gap  # each magnet gap grows
    np.testing.assert_allclose(shift, sink, rtol=2e-3)  # as tests/test_faults.py's bias
    assert sink == pytest.approx(10.171e-6, rel=1e-3)
    # each sensor reads its displacement plus its offset
    assert ts["u_read"][-1, 0] == pytest.approx(ts["u_sensor"][-1, 0] + b, abs=1e-10)


def test_sensor_offsets_are_recovered():
    """Offsets on z1 (+4 µm) and y1 (-3 µm) from a 4 ms levitated record with the issue's
    other perturbations known, seed 5: each inside its 95 % interval, within 0.1 µm."""
    offsets = {"electronics.sensor_offset.z1": 4e-6, "electronics.sensor_offset.y1": -3e-6}
    noise = {**NOISE, "seed": 5}
    data = measured(scenario({**TRUE, **offsets}, [noise], 0.004))
    cal = calibrate(scenario(TRUE, [noise], 0.004), data, list(offsets), noise_runs=8)
    for key, true in offsets.items():
        e = cal.estimates[key]
        assert e.identifiable and e.ci95[0] <= true <= e.ci95[1], (key, e)
        assert e.ci95[1] - e.value < 1e-7, (key, e)


def test_a_key_the_data_leave_undetermined_keeps_its_start_value():
    """S of no physical loop (1/(1 + 10/(j f)) at z1): the fit drives the mass to its lower
    bound, 0.1 kg; undetermined, it is held at its start value, in the estimates and in the
    calibrated scenario, and the note says where the fit had gone."""
    f = np.geomspace(1.0, 1e3, 50)
    data = FrequencyData(f, {"S_z1": 1.0 / (1.0 + 10.0 / (1j * f))}, "synthetic.csv")
    start = scenario({}, [], 0.01)
    cal = calibrate(start, data, ["table.mass", "electronics.sensor_offset.z1"])
    for key, value in (("table.mass", M0), ("electronics.sensor_offset.z1", 0.0)):
        e = cal.estimates[key]
        assert not e.identifiable and e.ci95 is None and e.value == value, (key, e)
        assert e.note.startswith("held at its start value")
    assert "its lower bound" in cal.estimates["table.mass"].note
    assert cal.scenario.params.table.mass == M0


def test_a_record_past_the_scenario_and_unbounded_noise_runs_are_refused(tmp_path, capsys):
    """A record 10 s late would stretch every twin run to 10 s (t counts from the scenario's
    start); --noise-runs is bounded (each realisation is runs and a Jacobian held)."""
    start = scenario({}, [], 0.004)
    t = 10.0 + np.arange(400) * 1e-5
    late = TimeSeriesData(t, {"gap_z1": np.full(t.size, 3e-4)}, "late.csv")
    with pytest.raises(ParameterError, match=r"late.csv: t: the samples run to 10.004 s, past the "
                                             r"end of .* \(0.004 s\)"):
        calibrate(start, late, ["table.mass"])
    assert main(["identify", str(tmp_path / "x.npz"), "--scenario", "scenarios/liftoff.toml",
                 "--fit", "table.mass", "--noise-runs", "1000000000"]) == 2
    assert capsys.readouterr().err.strip() == ("maglev-twin: error: --noise-runs: must be in "
                                               "[4, 256], got 1000000000")


def test_currents_are_predicted_from_the_voltages_only_when_noise_is_stated():
    """Without noise the twin's own currents are exact and the prediction's hold between
    samples is not (a noise-free lift-off put T_a 0.2 % off, outside its interval): the
    currents are then fitted as output error."""
    quiet, noisy = scenario({}, [], 0.002), scenario({}, [NOISE], 0.002)
    data = measured(quiet)
    fitted = list(data.signals)
    assert predicted_currents(quiet, data, fitted) is None
    assert predicted_currents(noisy, data, fitted) is not None
