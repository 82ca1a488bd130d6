"""`maglev-twin identify`: the cost of a record is bounded (README, Calibration).

A record longer than the caps (samples, frequencies, samples x keys) or sampled finer than the
twin's timestep is refused before any run, in one line naming the file and the limit, exit 2,
no output; what the fit keeps of a long record (its evaluation cache, the noise realisations)
is bounded. Real files in tmp_path, real CLI runs; the memory bound is measured.
"""

import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from maglev_twin.cli import main
from maglev_twin.io.measurements import MAX_FREQUENCIES, MAX_SAMPLES, TimeSeriesData
from maglev_twin.io.scenario import load_scenario
from maglev_twin.model.parameters import ParameterError
from maglev_twin.sim.calibration import MAX_SAMPLE_KEYS, check_record

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"
STEP = 2e-6
"""The twin's default timestep (s)."""


def identify(capsys, data: Path, out: Path, *keys: str) -> str:
    """Run identify on `data` in process; assert exit 2, one error line and no --out folder;
    return the line."""
    status = main(["identify", str(data), "--scenario", str(LIFTOFF), "--fit",
                   *(keys or ("table.mass",)), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert err[0].startswith("maglev-twin: error: ") and str(data) in err[0], err[0]
    assert not out.exists()
    return err[0]


def test_more_samples_than_the_cap_are_refused(tmp_path, capsys):
    """MAX_SAMPLES + 1 samples (npz, at the 2 us step) is one line giving the limit."""
    n = MAX_SAMPLES + 1
    np.savez(tmp_path / "long.npz", t=np.arange(n) * STEP, gap_z1=np.full(n, 3e-4))
    line = identify(capsys, tmp_path / "long.npz", tmp_path / "id")
    assert f"{n} samples, more than the {MAX_SAMPLES} identify takes" in line


def test_a_long_csv_is_refused_at_the_cap_without_reading_on(tmp_path, capsys):
    """A CSV is read row by row: the row past the cap is refused, so a bad row after it (or
    gigabytes of rows) is never reached."""
    path = tmp_path / "long.csv"
    t = np.arange(MAX_SAMPLES + 1) * STEP
    with open(path, "w") as handle:
        handle.write("t,gap_z1\n")
        np.savetxt(handle, np.column_stack([t, np.full(t.size, 3e-4)]), fmt="%.9g",
                   delimiter=",")
        handle.write("not,numbers\n")
    line = identify(capsys, path, tmp_path / "id")
    assert f"column 't': {MAX_SAMPLES + 1} samples, more than the {MAX_SAMPLES}" in line


def test_more_frequencies_than_the_cap_are_refused(tmp_path, capsys):
    n = MAX_FREQUENCIES + 1
    np.savez(tmp_path / "fr.npz", frequency_hz=np.geomspace(10.0, 1e4, n),
             channels=np.array(["z1"]), s_measured=np.ones((1, n), dtype=complex))
    line = identify(capsys, tmp_path / "fr.npz", tmp_path / "id")
    assert f"{n} frequencies, more than the {MAX_FREQUENCIES} identify takes" in line


def test_samples_finer_than_the_timestep_are_refused(tmp_path, capsys):
    """20 000 samples in 10 ms are 0.5 us apart, finer than the 2 us step: refused with the
    most samples the span takes (one a step)."""
    t = np.linspace(0.0, 0.01, 20_000)
    np.savez(tmp_path / "dense.npz", t=t, gap_z1=np.full(t.size, 3e-4))
    line = identify(capsys, tmp_path / "dense.npz", tmp_path / "id")
    assert "finer than the twin's timestep 2e-06 s" in line
    assert "decimate the record to at most 5001 samples" in line


def test_samples_times_keys_beyond_the_cap_are_refused(tmp_path, capsys):
    """100 000 samples at the step (0.2 s) with 4 keys fit; with 5 keys (600 000) they do not."""
    n = 100_000
    np.savez(tmp_path / "r.npz", t=np.arange(n) * STEP, gap_z1=np.full(n, 3e-4))
    keys = ("table.mass", "table.inertia_x", "table.inertia_y", "table.inertia_z",
            "geometry.delta")
    line = identify(capsys, tmp_path / "r.npz", tmp_path / "id", *keys)
    assert (f"{n} samples x (5 fitted keys + 1) is more than the {MAX_SAMPLE_KEYS}" in line
            and f"decimate the record to {MAX_SAMPLE_KEYS // 6} samples" in line)
    sc = load_scenario(LIFTOFF)
    check_record(sc, TimeSeriesData(np.arange(n) * STEP, {}, "r.npz"), 4)


def test_realistic_records_pass_the_checks():
    """1 s at 20 kHz with 4 keys, and 0.2 s at the twin's own 2 us step (its timestep rounded
    in t), pass; one sample more in the same span does not."""
    one_second = load_scenario(LIFTOFF, ["simulation.duration=1.0"])
    check_record(one_second, TimeSeriesData(np.arange(20_000) / 20e3, {}, "a.npz"), 4)
    sc = load_scenario(LIFTOFF)
    t = np.linspace(0.0, 0.2, 100_001)[:-1]  # 2 us apart, not exactly
    check_record(sc, TimeSeriesData(t, {}, "b.npz"), 4)
    with pytest.raises(ParameterError, match="finer than the twin's timestep"):
        check_record(sc, TimeSeriesData(np.linspace(0.0, t[-1], t.size + 1), {}, "c.npz"), 4)


def test_a_huge_record_is_refused_in_bounded_memory_and_time(tmp_path):
    """The hostile tester's record: 5 000 001 samples in 10 ms (80 MB). It took 24 GB until
    the OOM killer ended it after 77 s; now one line, in a fresh process peaking below 1.5 GB
    (measured 2026-12-24: 200 MB alone, 660 MB inside the full suite, whose session may be
    compiling numba's cache as it starts)."""
    t = np.linspace(0.0, 0.01, 5_000_001)
    np.savez(tmp_path / "m_dense.npz", t=t, gap_z1=np.full(t.size, 3e-4))
    code = ("import resource, sys\nfrom maglev_twin.cli import main\n"
            "status = main(sys.argv[1:])\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stdout)\n"
            "sys.exit(status)\n")
    run = subprocess.run([sys.executable, "-c", code, "identify", str(tmp_path / "m_dense.npz"),
                          "--scenario", str(LIFTOFF), "--fit", "table.mass", "--out",
                          str(tmp_path / "id")], capture_output=True, text=True, timeout=60)
    err = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(err) == 1, run.stderr
    assert f"5000001 samples, more than the {MAX_SAMPLES}" in err[0]
    assert int(run.stdout.strip()) / 1024 < 1500, run.stdout  # kB -> MB
    assert not (tmp_path / "id").exists()


def test_what_the_fit_keeps_of_a_long_record_is_bounded():
    """identify on 30 000 samples of 36 signals (a twin's worth) with 32 noise realisations:
    the deviations were kept whole (32 x 36 x 30 000 x 8 B = 276 MB, twice while stacked)
    and the cache up to 64 evaluations (550 MB): 995 MB traced. Now the realisations are
    reduced as they arrive and the cache holds at most 128 MiB (or the latest call); peak
    traced below 400 MB (measured 2026-12-24: 165 MB)."""
    from maglev_twin.analysis.identification import FitKey
    from maglev_twin.analysis.identification import identify as fit

    n = 30_000
    x = np.linspace(0.0, 1.0, n)
    shapes = [np.sin((k + 1) * x) for k in range(36)]
    names = ["gap_a"] + [f"vs_{k}" for k in range(35)]
    rng = np.random.default_rng(3)

    def model(vectors):
        return [{s: v[0] * y + v[1] * y**2 for s, y in zip(names, shapes, strict=True)}
                for v in vectors]

    def noisy(values, realisations):
        for _ in realisations:
            yield {s: 1e-3 * rng.standard_normal(n) for s in names}

    data = {"gap_a": 1.0 * shapes[0] + 0.5 * shapes[0] ** 2 + 1e-3 * rng.standard_normal(n)}
    keys = [FitKey("a", 0.9, 0.0, 10.0), FitKey("b", 0.6, 0.0, 10.0)]
    tracemalloc.start()
    try:
        result = fit(model, data, keys, noise_model=noisy, noise_runs=32)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.covariance == "noise simulation" and result.noise_runs == 64
    assert result.estimates["a"].value == pytest.approx(1.0, abs=1e-3)
    assert peak < 400e6, peak / 1e6


def test_newey_west_lags_past_the_direct_sum_by_fft():
    """hac_meat sums lags past HAC_DIRECT by FFT: the same meat as the direct sum (which cost
    n x lag: 13 s for 100 000 samples at lag 25 000)."""
    import maglev_twin.analysis.identification as ident

    rng = np.random.default_rng(1)
    g = rng.standard_normal((4000, 3)).cumsum(axis=0)
    r = rng.standard_normal(4000)
    fast = ident.hac_meat(g, r, 1000)
    direct = g * r[:, None]
    meat = direct.T @ direct
    for lg in range(1, 1001):
        c = direct[lg:].T @ direct[:-lg]
        meat += (1.0 - lg / 1001.0) * (c + c.T)
    assert np.allclose(fast, meat, rtol=1e-10, atol=1e-10 * np.abs(meat).max())



def test_the_help_states_the_caps():
    """`identify --help` gives the caps the code applies."""
    from maglev_twin.cli import identify as command

    for cap in (MAX_SAMPLES, MAX_SAMPLE_KEYS, MAX_FREQUENCIES):
        assert f"{cap:,}".replace(",", " ") in command.__doc__.replace("\n", " ")
