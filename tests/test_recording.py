"""The Rerun recording of a real twin run, read back with Rerun's own reader."""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc

from maglev_twin.io.recording import (
    GAP_EXAGGERATION,
    RECORDING_RATE_HZ,
    SIGNALS,
    TIMELINE,
    sample_indices,
    signal_columns,
)
from maglev_twin.io.recording import write_recording as record
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.model.geometry import build_geometry
from maglev_twin.sim.twin import RunResult, run_scenario, write_run

SHORT_LIFTOFF = {
    "scenario": {"name": "short_liftoff"},
    "simulation": {"duration": 0.01},
    "initial": {"on_pads": True},
    "parameters": {"control": {"vertical": {"kp": 20.0, "kd": 0.03, "ki": 10.0}}},
    "events": [{"time": 0.006, "kind": "force", "value": [0.0, 0.0, -5.0],
                "duration": 0.001, "detail": "downward push"}],
}
SHORT_FAULT = {
    "scenario": {"name": "short_bias"},
    "simulation": {"duration": 0.004},
    "events": [{"time": 0.001, "kind": "sensor_bias", "channel": "vertical", "value": 1e-6}],
}
FAULT_PATHS = {p for p, sig in SIGNALS.items() if sig.faults_only}


@pytest.fixture(scope="module")
def run_result() -> RunResult:
    return run_scenario(scenario_from_dict(SHORT_LIFTOFF, name="short_liftoff"))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, run_result: RunResult) -> Path:
    out = write_run(run_result, tmp_path_factory.mktemp("run") / "short_liftoff")
    record(run_result, out / "run.rrd")
    record(run_result, out / "all.rrd", rate_hz=math.inf)
    return out


@pytest.fixture(scope="module")
def rrd(run_dir: Path) -> Path:
    return run_dir / "run.rrd"


@pytest.fixture(scope="module")
def npz(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "timeseries.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def fault_rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    result = run_scenario(scenario_from_dict(SHORT_FAULT, name="short_bias"))
    assert result.summary["faults"]
    return record(result, tmp_path_factory.mktemp("fault") / "fault.rrd")


def read_component(path: Path, entity: str, component: str) -> tuple[np.ndarray, list]:
    """(int64 ns times, one list of values per row) of a temporal component, time-sorted."""
    times: list[int] = []
    rows: list = []
    for chunk in rc.RrdReader(path).store().stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        times += batch.column(TIMELINE).cast("int64").to_pylist()
        rows += batch.column(component).to_pylist()
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], [rows[k] for k in order]


def entities(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in rc.RrdReader(path).store().stream()}


def views(path: Path) -> dict[str, str]:
    """Blueprint views: origin (no leading slash) -> class identifier."""
    reader = rc.RrdReader(path)
    out: dict[str, str] = {}
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            for cls, origin in zip(batch.column("ViewBlueprint:class_identifier").to_pylist(),
                                   batch.column("ViewBlueprint:space_origin").to_pylist(),
                                   strict=True):
                out[origin[0].strip("/")] = cls[0]
    return out


def description(path: Path) -> str:
    doc = [c for c in rc.RrdReader(path).store().stream() if c.entity_path == "/description"]
    return doc[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]


def ns(t: np.ndarray) -> np.ndarray:
    return np.round(t * 1e9).astype(np.int64)


def test_entity_paths_exist_and_no_fault_panels_without_faults(rrd: Path) -> None:
    found = entities(rrd)
    expected = {f"/{p}" for p in SIGNALS if p not in FAULT_PATHS} | {
        "/world/stator/rails", "/world/table", "/world/table/body", "/world/table/magnets",
        "/world/table/sensors", "/world/table/gaps", "/world/travel", "/description"}
    assert expected <= found
    assert not {f"/{p}" for p in FAULT_PATHS} & found
    assert not FAULT_PATHS & set(views(rrd))


def test_fault_run_has_fault_and_power_panels(fault_rrd: Path) -> None:
    assert {f"/{p}" for p in FAULT_PATHS} <= entities(fault_rrd)
    assert set(views(fault_rrd)) >= FAULT_PATHS
    _, active = read_component(fault_rrd, "/signals/fault_active", "Scalars:scalars")
    assert np.array(active)[:, :4].max() == 1.0 and np.array(active)[:, 4:].max() == 0.0


def test_default_thinning_keeps_every_8th_sample_in_recorded_units(
        rrd: Path, npz: dict[str, np.ndarray]) -> None:
    step = round(1.0 / (RECORDING_RATE_HZ * (npz["t"][1] - npz["t"][0])))
    assert step == 8  # 100 kHz log, 12.5 kHz recording
    kept = np.arange(0, len(npz["t"]), step)
    np.testing.assert_array_equal(sample_indices(npz["t"], RECORDING_RATE_HZ), kept)
    for entity, sig in SIGNALS.items():
        if sig.faults_only:
            continue
        times, rows = read_component(rrd, f"/{entity}", "Scalars:scalars")
        np.testing.assert_array_equal(times, ns(npz["t"][kept]), err_msg=entity)
        np.testing.assert_allclose(np.array(rows), signal_columns(sig, npz)[kept], rtol=1e-12,
                                   atol=0, err_msg=entity)
    _, gaps = read_component(rrd, "/signals/gap_magnet", "Scalars:scalars")
    np.testing.assert_allclose(np.array(gaps), npz["gap_magnet"][kept] * 1e6, rtol=1e-12)
    assert np.min(gaps) > 250.0 and np.max(gaps) < 550.0  # µm: 0.3 mm nominal, 0.5 on pads
    _, x = read_component(rrd, "/signals/x_travel/x", "Scalars:scalars")
    np.testing.assert_allclose(np.array(x)[:, 0], npz["pose"][kept, 0] * 1e3, rtol=1e-12)
    _, yz = read_component(rrd, "/signals/pose/translation", "Scalars:scalars")
    assert np.array(yz).shape == (len(kept), 2)  # x is not in the µm panel
    assert "thinned to 12500 Hz" in description(rrd)


def test_inf_rate_keeps_every_sample(run_dir: Path, npz: dict[str, np.ndarray]) -> None:
    times, rows = read_component(run_dir / "all.rrd", "/signals/current", "Scalars:scalars")
    np.testing.assert_array_equal(times, ns(npz["t"]))
    np.testing.assert_allclose(np.array(rows), npz["current"], rtol=1e-12, atol=0)
    assert f"all {len(npz['t'])} samples" in description(run_dir / "all.rrd")


def test_default_rate_costs_a_few_mb_per_simulated_second(
        run_dir: Path, npz: dict[str, np.ndarray]) -> None:
    full, thinned = (run_dir / "all.rrd").stat().st_size, (run_dir / "run.rrd").stat().st_size
    n_full = len(npz["t"])
    n_thinned = len(sample_indices(npz["t"], RECORDING_RATE_HZ))
    per_sample = (full - thinned) / (n_full - n_thinned)  # bytes, fixed overhead removed
    assert 2e6 < per_sample * RECORDING_RATE_HZ < 8e6


def test_scene_follows_run(rrd: Path, npz: dict[str, np.ndarray], run_result: RunResult
                           ) -> None:
    e = GAP_EXAGGERATION
    kept = sample_indices(npz["t"], RECORDING_RATE_HZ)
    _, translation = read_component(rrd, "/world/table", "Transform3D:translation")
    translation = np.array(translation).reshape(-1, 3)
    np.testing.assert_allclose(translation[:, 0], npz["pose"][kept, 0], atol=1e-7)
    np.testing.assert_allclose(translation[:, 2], e * npz["pose"][kept, 2], atol=1e-7)
    _, vectors = read_component(rrd, "/world/table/gaps", "Arrows3D:vectors")
    vectors = np.array(vectors).reshape(len(kept), 6, 3)
    axes = build_geometry(run_result.params).axes
    np.testing.assert_allclose(np.einsum("nkj,kj->nk", vectors, axes),
                               e * npz["gap_magnet"][kept], rtol=1e-6)
    _, colors = read_component(rrd, "/world/table/magnets", "Points3D:colors")
    assert np.array(colors).shape == (len(kept), 6)


def test_events_and_description(rrd: Path, run_result: RunResult) -> None:
    events = run_result.summary["events"]
    assert "force" in [ev["kind"] for ev in events]
    times, text = read_component(rrd, "/events", "TextLog:text")
    assert len(times) == len(events)
    assert [row[0].split(":")[0] for row in text] == [ev["kind"] for ev in events]
    body = description(rrd)
    assert f"x{GAP_EXAGGERATION:g}" in body and "| µm |" in body and "| mm |" in body


def test_blueprint_panels(rrd: Path) -> None:
    found = views(rrd)
    assert {"3D", "TextLog", "TimeSeries", "TextDocument"} <= set(found.values())
    panels = {sig.panel or p for p, sig in SIGNALS.items() if not sig.faults_only}
    assert panels | {"world", "events"} <= set(found)
    assert found["signals/x_travel"] == "TimeSeries"  # x and its reference, in their own panel


def test_rrd_verify(rrd: Path) -> None:
    exe = shutil.which("rerun")
    assert exe, "the rerun CLI ships in the rerun-sdk wheel"
    subprocess.run([exe, "analytics", "disable"], capture_output=True, check=False)
    done = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_explicit_rate(tmp_path: Path, run_result: RunResult) -> None:
    t = np.asarray(run_result.timeseries["t"])
    rate = 2.0 / (t[-1] - t[0])  # about three samples
    path = record(run_result, tmp_path / "slow.rrd", rate_hz=rate)
    times, _ = read_component(path, "/signals/current", "Scalars:scalars")
    assert 2 <= len(times) <= 4 < len(t)
    assert f"thinned to {rate:g} Hz" in description(path)
    with pytest.raises(ValueError, match="rate_hz"):
        record(run_result, tmp_path / "bad.rrd", rate_hz=0.0)
    assert not (tmp_path / "bad.rrd").exists()


def test_failure_leaves_nothing(tmp_path: Path, run_result: RunResult) -> None:
    broken = RunResult(run_result.summary, {k: v for k, v in run_result.timeseries.items()
                                            if k != "force"}, run_result.scenario,
                       run_result.params)
    with pytest.raises(KeyError, match="force"):
        record(broken, tmp_path / "broken.rrd")
    assert list(tmp_path.iterdir()) == []
