"""Measured sensitivity (ISO 14839-3 injection at a sensor output) in the MuJoCo twin against
the linear model's S = 1/(1 + L), L cut at the same sensor output."""

import json
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.analysis import sensitivity as sen
from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import channel_loop, loop_margins
from maglev_twin.cli import main
from maglev_twin.io.scenario import load_scenario
from maglev_twin.sim import sensitivity as ss
from maglev_twin.sim.injection import DEFAULT_AMPLITUDE, Injection
from maglev_twin.sim.twin import Twin

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="module")
def plan_b() -> ss.Plan:
    return ss.plan(load_scenario(SCENARIOS / "liftoff_B.toml"))


def _report(pl: ss.Plan, channel: int, grid: np.ndarray, passes: int = 2
            ) -> tuple[ss.Measurement, dict]:
    points = ss.measure_sine(pl, [channel], grid, DEFAULT_AMPLITUDE, refine_passes=passes)
    m = ss.assemble(pl, "sine", DEFAULT_AMPLITUDE, [channel], points)
    return m, ss.channel_report(m, 0)


@pytest.mark.parametrize(("channel", "ms", "f", "zone"), [(0, 3.720, 2967.0, "B"),
                                                          (4, 1.768, 2316.0, "A")])
def test_set_b_measured_peak_within_2_percent(plan_b: ss.Plan, channel: int, ms: float,
                                              f: float, zone: str) -> None:
    # z1 (vertical) and y1 (lateral); a band of +-10 % around the peak, refined twice
    m, e = _report(plan_b, channel, np.geomspace(0.9 * f, 1.1 * f, 4))
    assert e["ms_analytic"] == pytest.approx(ms, rel=1e-3)  # README's margins table
    assert e["peak_hz_analytic"] == pytest.approx(f, rel=1e-3)
    # a decentralised law: cut at the sensor output or at the amplifier input, the same loop
    model = build_linear_model(plan_b.scenario.params, controller=plan_b.scenario.controller)
    assert loop_margins(channel_loop(model, channel)).ms == pytest.approx(e["ms_analytic"],
                                                                          rel=1e-9)
    assert abs(e["ms_error_rel"]) < 0.02 and abs(e["peak_hz_error_rel"]) < 0.02
    assert e["zone_measured"] == e["zone_analytic"] == zone
    assert not e["saturated_points"] and e["max_limit_fraction"] < 0.5
    # every point, not only the peak: the twin's loop is the continuous one
    assert np.max(np.abs(m.s_measured / m.s_analytic - 1)) < 2e-3
    assert np.all(m.coherence > 1 - 1e-4)


def test_modal_measured_peak_within_2_percent() -> None:
    pl = ss.plan(load_scenario(SCENARIOS / "modal.toml"))
    _, e = _report(pl, 0, np.geomspace(1300.0, 1700.0, 4))
    assert e["ms_analytic"] == pytest.approx(1.52, abs=0.005)
    assert abs(e["ms_error_rel"]) < 0.02 and abs(e["peak_hz_error_rel"]) < 0.02
    assert e["zone_measured"] == "A"


def test_digital_scenario_against_its_sampled_loop() -> None:
    pl = ss.plan(load_scenario(SCENARIOS / "modal_digital.toml"))
    assert pl.sample_steps == 5 and pl.analytic_kind.startswith("sampled loop")
    m, e = _report(pl, 0, np.geomspace(2400.0, 2900.0, 4))
    assert abs(e["ms_error_rel"]) < 0.02 and abs(e["peak_hz_error_rel"]) < 0.02
    assert np.all(m.clamped == 0) and e["max_coherence_loss"] < 1e-4
    # sampling at 100 kHz turns the continuous law's zone A (M_s 1.52 at 1.48 kHz) into D
    assert e["zone_measured"] == "D" and e["ms_measured"] > 5
    assert e["continuous_approximation"]["ms"] == pytest.approx(1.52, abs=0.005)


def test_saturating_amplitude_is_found_and_reported(plan_b: ss.Plan) -> None:
    f = np.array([2967.0])
    small = ss.measure_sine(plan_b, [0], f, DEFAULT_AMPLITUDE, refine_passes=0)[0]
    big = ss.measure_sine(plan_b, [0], f, 1e-3, refine_passes=0)[0]
    assert small.clamped == 0 and big.clamped > 0
    # linear below the limit: the current scales with the amplitude, so 1 mV would need
    # (limit fraction at 0.1 mV) x 10 > 1 of the limit
    assert small.limit_fraction * 10 > 1.0
    assert big.limit_fraction == pytest.approx(1.0, abs=1e-9)
    m = ss.assemble(plan_b, "sine", 1e-3, [0], [big])
    e = ss.channel_report(m, 0)
    (pt,) = e["saturated_points"]
    assert pt["frequency_hz"] == 2967.0 and pt["clamped_channel_steps"] == big.clamped
    assert pt["abs_s_deviation_rel"] < -0.1  # clipping lowers the loop gain's effect on |S|
    assert e["linear_limit_amplitude_V"] == pytest.approx(1e-3)


def test_noise_h1_matches_analytic_near_the_peak(plan_b: ss.Plan) -> None:
    points = ss.measure_noise(plan_b, [0], DEFAULT_AMPLITUDE, 1000.0, 5000.0, duration=0.1)
    m = ss.assemble(plan_b, "noise", DEFAULT_AMPLITUDE, [0], points)
    e = ss.channel_report(m, 0)
    assert abs(e["ms_error_rel"]) < 0.02 and abs(e["peak_hz_error_rel"]) < 0.02
    assert e["max_coherence_loss"] < 0.01


def test_zero_injection_leaves_the_run_unchanged() -> None:
    sc = load_scenario(SCENARIOS / "liftoff_B.toml", ["simulation.duration=0.004"])
    plain = Twin(sc).run().timeseries
    zero = Twin(sc, injection=Injection(0, 0, 0.0, 1000.0)).run().timeseries
    # the same loop (its exact step has extra zero inputs: the matrices agree to round-off)
    for key in ("current", "sensor_voltage", "controller_output", "pose"):
        scale = np.abs(plain[key]).max()
        np.testing.assert_allclose(zero[key], plain[key], rtol=0, atol=1e-6 * scale)


def test_lock_in_and_peak_by_hand() -> None:
    t = np.arange(400) / 400 * 2 / 50.0  # two periods of 50 Hz
    y = 0.3 * np.cos(2 * np.pi * 50 * t - 0.4) + 1.0 + 2.0 * t
    v, fraction = sen.lock_in(t, y, 50.0)
    assert v == pytest.approx(0.3 * np.exp(-0.4j), abs=1e-12) and fraction == pytest.approx(1)
    f = np.array([1.0, 2.0, 4.0])
    assert sen.peak(f, 5.0 - (np.log(f) - np.log(2.5)) ** 2) == pytest.approx((5.0, 2.5))
    assert sen.log_grid(10.0, 1e4, 8).size == 25


def test_cli_json_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sens"
    assert main(["sensitivity", str(SCENARIOS / "liftoff_B.toml"), "--channels", "z1",
                 "--f-low", "2800", "--f-high", "3150", "--per-decade", "100", "--refine", "0",
                 "--out", str(out), "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["channels"]) == {"z1"} and report["zone"] == "B"
    assert {"ms_measured", "ms_analytic", "peak_hz_measured", "peak_hz_analytic",
            "zone_measured", "zone_analytic", "max_coherence_loss"} <= set(
                report["channels"]["z1"])
    with np.load(out / "sensitivity.npz") as arrays:
        assert arrays["s_measured"].dtype == np.complex128
        assert arrays["s_measured"].shape == arrays["coherence"].shape == (
            1, arrays["frequency_hz"].size)
        assert list(arrays["channels"]) == ["z1"]
    assert (out / "bode_z1.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text())["channels"]["z1"]["ms_measured"] == (
        report["channels"]["z1"]["ms_measured"])
    assert report["channels"]["z1"]["peak_in_band"] and report["peaks_in_band"]
    # a band below set B's 2967 Hz peak: its largest |S| is on the edge, a lower bound only
    assert main(["sensitivity", str(SCENARIOS / "liftoff_B.toml"), "--channels", "z1",
                 "--f-low", "2000", "--f-high", "2500", "--per-decade", "30", "--refine", "0",
                 "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "the peak lies outside 2000-2500 Hz" in text and "or worse measured" in text
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["channels"]["z1"]["peak_in_band"] and not summary["peaks_in_band"]
    assert summary["channels"]["z1"]["ms_measured"] < summary["channels"]["z1"]["ms_analytic"]


@pytest.mark.parametrize("args, needle", [
    (["scenarios/liftoff_B.toml", "--channels", "z1", "--f-high", "1e9"], "225000 Hz"),
    (["scenarios/digital_20khz.toml", "--channels", "z1", "--f-high", "15000"], "9000 Hz"),
    (["scenarios/liftoff_B.toml", "--per-decade", "100000"], "--per-decade: at most 200"),
    (["scenarios/liftoff_B.toml", "--f-low", "0.001"],  # 2025 s of 2 µs steps
     "--f-low: 0.001 Hz is too low to measure: a point there is a run the twin refuses "
     "(simulation.duration: 2025 s at 2e-06 s is 1012500000 steps"),
])
def test_frequencies_beyond_the_loops_nyquist_are_refused(args, needle, capsys):
    """Nothing above 0.9 of the loop's Nyquist frequency (the physics step's for an analog
    loop, the sample rate's for a digital one) can be measured: refused, not clipped."""
    root = Path(__file__).resolve().parents[1]
    assert main(["sensitivity", str(root / args[0]), *args[1:]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
