"""The Rerun recording of a real twin run, read back with Rerun's own reader."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rc

from maglev_twin.io.recording import GAP_EXAGGERATION, SIGNALS, TIMELINE, signal_columns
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


@pytest.fixture(scope="module")
def run_result() -> RunResult:
    return run_scenario(scenario_from_dict(SHORT_LIFTOFF, name="short_liftoff"))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, run_result: RunResult) -> Path:
    out = write_run(run_result, tmp_path_factory.mktemp("run") / "short_liftoff")
    record(run_result, out / "run.rrd")
    return out


@pytest.fixture(scope="module")
def rrd(run_dir: Path) -> Path:
    return run_dir / "run.rrd"


@pytest.fixture(scope="module")
def npz(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "timeseries.npz") as data:
        return {k: data[k] for k in data.files}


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


def ns(t: np.ndarray) -> np.ndarray:
    return np.round(t * 1e9).astype(np.int64)


def test_entity_paths_exist(rrd: Path) -> None:
    entities = {chunk.entity_path for chunk in rc.RrdReader(rrd).store().stream()}
    expected = {f"/{p}" for p in SIGNALS} | {
        "/world/stator/rails", "/world/table", "/world/table/body", "/world/table/magnets",
        "/world/table/sensors", "/world/table/gaps", "/world/travel", "/description"}
    assert expected <= entities


def test_every_sample_recorded_with_npz_values(rrd: Path, npz: dict[str, np.ndarray]) -> None:
    for entity, (key, _, names) in SIGNALS.items():
        times, rows = read_component(rrd, f"/{entity}", "Scalars:scalars")
        expected = signal_columns(key, names, npz)
        assert len(times) == len(npz["t"]), entity
        np.testing.assert_array_equal(times, ns(npz["t"]))
        np.testing.assert_allclose(np.array(rows), expected, rtol=1e-12, atol=0, err_msg=entity)


def test_scene_follows_run(rrd: Path, npz: dict[str, np.ndarray], run_result: RunResult
                           ) -> None:
    e = GAP_EXAGGERATION
    _, translation = read_component(rrd, "/world/table", "Transform3D:translation")
    translation = np.array(translation).reshape(-1, 3)
    np.testing.assert_allclose(translation[:, 0], npz["pose"][:, 0], atol=1e-7)
    np.testing.assert_allclose(translation[:, 2], e * npz["pose"][:, 2], atol=1e-7)
    _, vectors = read_component(rrd, "/world/table/gaps", "Arrows3D:vectors")
    vectors = np.array(vectors).reshape(len(npz["t"]), 6, 3)
    axes = build_geometry(run_result.params).axes
    np.testing.assert_allclose(np.einsum("nkj,kj->nk", vectors, axes), e * npz["gap_magnet"],
                               rtol=1e-6)
    _, colors = read_component(rrd, "/world/table/magnets", "Points3D:colors")
    assert np.array(colors).shape == (len(npz["t"]), 6)


def test_events_and_description(rrd: Path, run_result: RunResult) -> None:
    events = run_result.summary["events"]
    assert "force" in [ev["kind"] for ev in events]
    times, text = read_component(rrd, "/events", "TextLog:text")
    assert len(times) == len(events)
    assert [row[0].split(":")[0] for row in text] == [ev["kind"] for ev in events]
    doc = [c for c in rc.RrdReader(rrd).store().stream() if c.entity_path == "/description"]
    body = doc[0].to_record_batch().column("TextDocument:text").to_pylist()[0][0]
    assert f"x{GAP_EXAGGERATION:g}" in body and "all " in body


def test_blueprint_present(rrd: Path) -> None:
    reader = rc.RrdReader(rrd)
    assert reader.blueprints()
    classes, origins = [], []
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            classes += [v[0] for v in batch.column("ViewBlueprint:class_identifier").to_pylist()]
            origins += [v[0].strip("/")
                        for v in batch.column("ViewBlueprint:space_origin").to_pylist()]
    assert {"3D", "TextLog", "TimeSeries", "TextDocument"} <= set(classes)
    assert {p for p in SIGNALS if p != "signals/x_reference"} | {"world", "events"} <= set(
        origins)


def test_rrd_verify(rrd: Path) -> None:
    exe = shutil.which("rerun")
    assert exe, "the rerun CLI ships in the rerun-sdk wheel"
    subprocess.run([exe, "analytics", "disable"], capture_output=True, check=False)
    done = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_decimation_only_on_request(tmp_path: Path, run_result: RunResult) -> None:
    t = np.asarray(run_result.timeseries["t"])
    rate = 2.0 / (t[-1] - t[0])  # about three samples
    path = record(run_result, tmp_path / "slow.rrd", rate_hz=rate)
    times, _ = read_component(path, "/signals/current", "Scalars:scalars")
    assert 2 <= len(times) <= 4 < len(t)
    doc = [c for c in rc.RrdReader(path).store().stream() if c.entity_path == "/description"]
    assert "decimated on request" in doc[0].to_record_batch().column(
        "TextDocument:text").to_pylist()[0][0]


def test_failure_leaves_nothing(tmp_path: Path, run_result: RunResult) -> None:
    broken = RunResult(run_result.summary, {k: v for k, v in run_result.timeseries.items()
                                            if k != "force"}, run_result.scenario,
                       run_result.params)
    with pytest.raises(KeyError, match="force"):
        record(broken, tmp_path / "broken.rrd")
    assert list(tmp_path.iterdir()) == []
