"""Loop margins: a hand-checkable loop, the ISO 14839-3 zones, and the table's channels."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import control
import numpy as np
import pytest

from maglev_twin import Parameters
from maglev_twin.analysis.linear_model import build_linear_model
from maglev_twin.analysis.margins import (
    OMEGA,
    channel_loop,
    channel_margins,
    frequency_response,
    iso_zone,
    loop_margins,
    sensitivity_peaks,
)
from maglev_twin.cli import main


def test_hand_loop_margins() -> None:
    """L = 2/(s+1)^3: phase -180 deg at w = sqrt(3) where |L| = 2/8, so GM = 4 exactly;
    |L| = 1 at w_c = sqrt(2^(2/3) - 1), PM = 180 - 3 atan(w_c); Ms from |1 + L| by brute force."""
    loop = control.tf([2.0], [1.0, 3.0, 3.0, 1.0])
    w = np.geomspace(1e-2, 1e2, 4000)
    m = loop_margins(loop, omega=w)
    wc = np.sqrt(2 ** (2 / 3) - 1)
    assert m.gm_high == pytest.approx(4.0, rel=1e-6)
    assert m.gm_low == 0.0
    assert m.pm_deg == pytest.approx(180 - 3 * np.degrees(np.arctan(wc)), abs=1e-6)
    assert m.pm_frequency_hz == pytest.approx(wc / (2 * np.pi), rel=1e-6)
    dense = np.geomspace(1e-2, 1e2, 400_000)
    s = 1j * dense
    ms_brute = np.max(1 / np.abs(1 + 2 / (s + 1) ** 3))
    assert m.ms == pytest.approx(ms_brute, rel=1e-6)
    gm, pm, sm, *_ = control.stability_margins(loop)
    assert (m.gm_high, m.pm_deg, m.ms) == pytest.approx((gm, pm, 1 / sm), rel=1e-5)
    assert m.zone == "A"


@pytest.mark.parametrize("ms, zone", [(1.0, "A"), (2.999, "A"), (3.0, "B"), (3.99, "B"),
                                      (4.0, "C"), (4.99, "C"), (5.0, "D"), (np.inf, "D")])
def test_iso_zones(ms: float, zone: str) -> None:
    assert iso_zone(ms) == zone


@pytest.fixture(scope="module")
def margins_b() -> list:
    return channel_margins(Parameters())


def test_gain_set_b_zones_and_gain_window_by_eigenvalues(margins_b: list) -> None:
    by = {m.channel: m for m in margins_b}
    assert by["z1"].zone == "B" and 3.0 < by["z1"].ms < 4.0
    assert by["y1"].zone == "A"
    assert by["z1"].ms == pytest.approx(by["z4"].ms, rel=1e-9)  # symmetric channels
    model = build_linear_model(Parameters())
    for k, name, factor in ((0, "z1", by["z1"].gm_high), (4, "y1", by["y1"].gm_high),
                            (4, "y1", by["y1"].gm_low)):
        loop = channel_loop(model, k)
        direction = 1 if factor > 1 else -1
        for scale, stable in ((1 - 0.02 * direction, True), (1 + 0.02 * direction, False)):
            poles = control.poles(control.feedback(loop * (factor * scale), 1))
            poles = poles[np.abs(poles) > 1e-6]  # the structural warp zero
            assert (poles.real.max() < 0) == stable, (name, factor, scale)
    # losing one vertical loop leaves three for three DOF: no lower gain limit there
    assert by["z1"].gm_low == 0.0 and by["y1"].gm_low > 0


def test_broken_loop_closes_to_the_closed_loop_poles() -> None:
    model = build_linear_model(Parameters())
    closed = control.poles(control.feedback(channel_loop(model, 2), 1))
    np.testing.assert_allclose(np.sort_complex(closed), np.sort_complex(
        np.linalg.eigvals(model.a)), rtol=1e-6, atol=1e-6)


def test_fast_sensitivity_and_python_control_agree(margins_b: list) -> None:
    model = build_linear_model(Parameters())
    fast = sensitivity_peaks(model.a, model, [0, 4], OMEGA, n_structural=1)
    assert fast == pytest.approx([margins_b[0].ms, margins_b[4].ms], rel=1e-2)
    r = frequency_response(channel_loop(model, 4), OMEGA)
    _, pm, sm, *_ = control.stability_margins(
        (np.abs(r), np.degrees(np.unwrap(np.angle(r))), OMEGA))
    assert pm == pytest.approx(margins_b[4].pm_deg, abs=0.05)
    assert 1 / sm == pytest.approx(margins_b[4].ms, rel=1e-3)


def test_margins_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "a.toml"
    path.write_text("[parameters.control.vertical]\nkp = 150.0\n")
    assert main(["margins", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["zone"] == "D" and not out["channels"][0]["closed_loop_stable"]
    assert main(["margins", str(tmp_path / "missing.toml"), "--maps", str(tmp_path / "m")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("gains", [
    "kp = 1e-300\nkd = 1e-300\nki = 1e-300\ntd = 1.0",
    "kp = 0.0\nkd = 1e-310\nki = 0.0",
    "kp = 0.0\nkd = 5e-324\nki = 0.0",
], ids=["1e-300", "subnormal-kd", "smallest-kd"])
def test_gains_near_the_smallest_double_are_the_no_gain_loop_without_warnings(tmp_path, capsys,
                                                                              gains):
    """Gains of 1e-300 or a subnormal K_d (in range) are the loop with no gain: |S| = 1, no
    gain crossover (printed "none", not "nan"), and no RuntimeWarning (scipy's balancing
    warned casting its unused permutation once the scales reached 2^491; 1/|L| overflowed at
    a phase crossover of a subnormal loop)."""
    toml = tmp_path / "tiny.toml"
    toml.write_text(f'[scenario]\nname = "tiny"\n[parameters.control.vertical]\n{gains}\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["margins", str(toml)]) == 0
    out = capsys.readouterr().out.splitlines()
    z1 = next(line.split() for line in out if line.startswith("z1"))
    assert z1[3:7] == ["inf", "none", "1.000", "0.00"]
    assert "nan" not in "\n".join(out)
