"""Lift-off figure from real (short) twin runs: produced, non-empty, labelled."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from maglev_twin.io.figures import plot_liftoff
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.sim.twin import run_scenario

GAINS = {"A": (150.0, 0.03), "B": (20.0, 0.03), "C": (20.0, 0.005), "D": (20.0, 0.002)}


@pytest.fixture(scope="module")
def liftoff_runs() -> dict:
    runs = {}
    for name, (kp, kd) in GAINS.items():
        data = {"scenario": {"name": f"liftoff_{name}"},
                "simulation": {"duration": 0.004},
                "initial": {"on_pads": True},
                "parameters": {"control": {"vertical": {"kp": kp, "kd": kd, "ki": 10.0}}}}
        runs[name] = run_scenario(scenario_from_dict(data, name=f"liftoff_{name}"))
    return runs


def test_liftoff_figure_is_written_and_not_blank(tmp_path: Path, liftoff_runs: dict) -> None:
    out = plot_liftoff(liftoff_runs, tmp_path / "fig" / "liftoff_z1.png", channel="z1")
    assert out.is_file() and out.stat().st_size > 10_000
    image = imread(out)
    assert image.ndim == 3 and image.shape[0] > 400
    assert np.std(image[..., :3]) > 0.05  # more than a blank canvas
    assert [p.name for p in out.parent.iterdir()] == ["liftoff_z1.png"]


def test_liftoff_rejects_unknown_channel(tmp_path: Path, liftoff_runs: dict) -> None:
    with pytest.raises(ValueError, match="channel"):
        plot_liftoff(liftoff_runs, tmp_path / "x.png", channel="z9")
    assert not (tmp_path / "x.png").exists()
