"""Figures from real (short) twin runs and real stability maps: what they show, not only that
they are written."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from matplotlib.lines import Line2D
from matplotlib.text import Annotation

from maglev_twin.analysis.margins import sensitivity_map
from maglev_twin.analysis.stability import Bound, Direction, stability_map
from maglev_twin.cli import main
from maglev_twin.io.figures import liftoff_figure, plot_liftoff, run_figure
from maglev_twin.io.region_plot import METHOD_NAMES, region_figure, region_grid
from maglev_twin.io.scenario import scenario_from_dict
from maglev_twin.model.parameters import Parameters
from maglev_twin.sim.twin import RunResult, run_scenario, write_run

GAINS = {"A": (150.0, 0.03), "B": (20.0, 0.03), "C": (20.0, 0.005), "D": (20.0, 0.002)}
FAULT_RUN = {
    "scenario": {"name": "short_limit"},
    "simulation": {"duration": 0.004},
    "motor": {"distance": 1e-4, "vmax": 0.1, "amax": 2.0, "start": 0.0},
    "events": [{"time": 0.001, "kind": "current_limit", "channel": "vertical", "value": 0.05,
                "duration": 0.001},
               {"time": 0.0015, "kind": "force", "value": [0.0, 0.0, -50.0],
                "duration": 5e-4}],
}


@pytest.fixture(scope="module")
def liftoff_runs() -> dict[str, RunResult]:
    runs = {}
    for name, (kp, kd) in GAINS.items():
        data = {"scenario": {"name": f"liftoff_{name}"},
                "simulation": {"duration": 0.004},
                "initial": {"on_pads": True},
                "parameters": {"control": {"vertical": {"kp": kp, "kd": kd, "ki": 10.0}}}}
        runs[name] = run_scenario(scenario_from_dict(data, name=f"liftoff_{name}"))
    return runs


@pytest.fixture(scope="module")
def fault_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    result = run_scenario(scenario_from_dict(FAULT_RUN, name="short_limit"))
    return write_run(result, tmp_path_factory.mktemp("runs") / "short_limit")


def read_run(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    summary = json.loads((folder / "summary.json").read_text())
    with np.load(folder / "timeseries.npz") as data:
        return summary, {k: data[k] for k in data.files}


def lines(ax, label: str) -> list[Line2D]:
    return [ln for ln in ax.get_lines() if ln.get_label() == label]


def test_liftoff_figure_rows_show_gap_current_limits_and_end_of_run(
        liftoff_runs: dict[str, RunResult]) -> None:
    fig = liftoff_figure(liftoff_runs, channel="z1")
    axes = np.array(fig.axes).reshape(4, 3)
    low, high = liftoff_runs["A"].params.current_limits()
    for row, name in enumerate(GAINS):
        gap_ax, cur_ax, zoom_ax = axes[row]
        assert gap_ax.get_title(loc="left").startswith(f"{name}: $K_p$")
        assert "(µm)" in gap_ax.get_ylabel() and gap_ax.get_ylim() == (0.0, 600.0)
        (limit_line, lower_line) = [ln for ln in cur_ax.get_lines() if ln.get_ls() == "--"]
        assert set(limit_line.get_ydata()) == {high[0]} and set(lower_line.get_ydata()) == {
            low[0]}
        current = lines(cur_ax, "z1 current")[0].get_ydata()
        np.testing.assert_allclose(current, liftoff_runs[name].timeseries["current"][:, 0])
        assert "last 1 ms, peak to peak" in zoom_ax.get_title(loc="left")
        assert zoom_ax.get_xlim()[1] >= 0.0 >= zoom_ax.get_xlim()[0] >= -1.1
    assert high[0] == pytest.approx(0.9053, abs=1e-4) and low[0] == -1.0
    legend = {t.get_text() for t in fig.legends[0].get_texts()}
    assert {"z1 gap", "nominal gap", "z1 current", "current limits"} <= legend


def test_liftoff_rejects_unknown_channel(tmp_path: Path, liftoff_runs: dict) -> None:
    with pytest.raises(ValueError, match="channel"):
        plot_liftoff(liftoff_runs, tmp_path / "x.png", channel="z9")
    assert not (tmp_path / "x.png").exists()


def test_run_figure_panels_limits_and_markers(fault_run_dir: Path) -> None:
    summary, ts = read_run(fault_run_dir)
    schedule = summary["current_limits_A"]["z1"]
    assert [row[0] for row in schedule] == pytest.approx([0.0, 0.001, 0.002])
    assert schedule[1][1:] == [-0.05, 0.05]
    fig = run_figure(summary, ts)
    axes = np.array(fig.axes[:8]).reshape(4, 2)
    titles = [ax.get_title() for ax in axes.flat]
    assert titles == ["vertical gaps", "vertical currents", "lateral gaps", "lateral currents",
                      "vertical pair forces", "lateral pair forces", "linear motor force",
                      "x travel against its reference"]
    assert all("(µm)" in ax.get_ylabel() for ax in axes[:2, 0])
    assert axes[3, 1].get_ylabel() == "x (mm)"
    np.testing.assert_allclose(lines(axes[3, 1], "x (CoM)")[0].get_ydata(),
                               ts["pose"][:, 0] * 1e3)
    limit = lines(axes[0, 1], "current limits")[0]
    assert {0.05, 0.9053} <= {round(float(v), 4) for v in limit.get_ydata()}
    assert lines(axes[1, 1], "current limits")  # lateral: ±1 A
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "current_limit (z1, z2, z3, z4), 1 to 2 ms" in legend
    assert any(text.startswith("force at 1.5 ms") for text in legend)
    assert all(len(ax.patches) == 1 for ax in axes.flat)  # the fault interval, shaded
    assert axes[2, 1].get_ylim()[1] - axes[2, 1].get_ylim()[0] >= 1.0  # no round-off zoom


def test_plot_command_writes_png_and_refuses_bad_input(
        tmp_path: Path, fault_run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs" / "run.png"
    assert main(["plot", str(fault_run_dir), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert imread(out).shape[:2] == (1100, 1300)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "summary.json").write_text((fault_run_dir / "summary.json").read_text())
    _, ts = read_run(fault_run_dir)
    np.savez(broken / "timeseries.npz", **{k: v for k, v in ts.items() if k != "force"})
    cases = [([str(tmp_path / "nowhere")], "not a folder"),
             ([str(broken)], "missing time series force"),
             ([str(fault_run_dir), "--out", str(tmp_path / "run.pdf")], "give a .png"),
             ([str(fault_run_dir), "--out", str(tmp_path)], "is a folder")]
    for argv, problem in cases:
        assert main(["plot", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("maglev-twin: error: ") and problem in err
        assert err.count("\n") == 1
    assert not (broken / "plot.png").exists() and not (tmp_path / "run.pdf").exists()
    (broken / "summary.json").write_text('{"events": [{"kind": "force"}]}')
    assert main(["plot", str(broken)]) == 2
    assert "events" in capsys.readouterr().err


@pytest.fixture(scope="module")
def vertical_map() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    p = Parameters()
    kp, kd = region_grid(p)
    mask, method = stability_map(p, Direction.VERTICAL, kp, kd, ki=10.0)
    return mask, kp, kd, method


def label_boxes(fig) -> dict[str, object]:
    renderer = fig.canvas.get_renderer()
    ax = fig.axes[0]
    return {a.get_text(): a.get_window_extent(renderer) for a in ax.texts
            if isinstance(a, Annotation)}


def test_region_figure_log_axes_legend_and_labels_apart(vertical_map: tuple) -> None:
    mask, kp, kd, method = vertical_map
    assert method == "routh" and len(kp) >= 300
    bounds = {"kp_min": Bound("kp_min", 0.5595, 0.5595, 0.04074, "pitch"),
              "kp_max": Bound("kp_max", 108.1, 108.1, 0.02035, "heave"),
              "kd_min": Bound("kd_min", 2.297e-4, 1.5, 2.297e-4, "pitch"),
              "kd_max": Bound("kd_max", 0.04074, 0.5597, 0.04074, "heave")}
    fig = region_figure(mask, kp, kd, title="vertical, K_i = 10 1/s", method=method,
                        bounds=bounds, points=dict(GAINS.items()),
                        paper_box=(0.3, 141.5, 0.0, 0.052))
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert ax.get_ylim()[0] < 2.297e-4 < 0.052 < ax.get_ylim()[1]  # K_d,min on the axis
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"stable ({METHOD_NAMES['routh']})" in legend
    assert "stability boundary" in legend and any("paper" in t for t in legend)
    assert "(routh)" not in ax.get_title()
    boxes = label_boxes(fig)
    assert "kp_min = 0.5595 (pitch)\nkd_max = 0.04074 (heave)" in boxes  # one shared label
    frame = ax.get_window_extent(fig.canvas.get_renderer())
    names = list(boxes)
    for i, a in enumerate(names):
        box = boxes[a]
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0, a
        for b in names[i + 1:]:
            assert not box.overlaps(boxes[b]), (a, b)
    assert {"C (20, 0.005 s)", "D (20, 0.002 s)"} <= set(boxes)


def test_zone_map_contours_labelled_and_operating_point_named(vertical_map: tuple) -> None:
    mask, kp, kd, method = vertical_map
    p = Parameters()
    zkp, zkd = np.geomspace(0.4, 150.0, 7), np.geomspace(1.5e-4, 0.06, 6)
    ms = sensitivity_map(p, Direction.VERTICAL, zkp, zkd)
    fig = region_figure(mask, kp, kd, title="zones", method=method, zones=(zkp, zkd, ms),
                        points={"liftoff": (20.0, 0.03)})
    ax = fig.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"Ms = 3: zone A | B", "Ms = 4: zone B | C", "Ms = 5: zone C | D",
            "zone A (Ms < 3)"} <= set(legend)
    texts = {t.get_text() for t in ax.texts}
    assert {"Ms 3", "Ms 4", "Ms 5"} <= texts
    assert "liftoff (20, 0.03 s) = gain set B" in texts


def test_verdict_markers_distinct(vertical_map: tuple) -> None:
    mask, kp, kd, method = vertical_map
    points = [{"kp": 10.0, "kd": 0.01, "twin_stable": True, "eig_stable": True},
              {"kp": 1.0, "kd": 8e-4, "twin_stable": True, "eig_stable": True,
               "near_boundary": True},
              {"kp": 1000.0, "kd": 0.1, "twin_stable": False, "eig_stable": False},
              {"kp": 10.0, "kd": 6e-4, "twin_stable": False, "eig_stable": False,
               "near_boundary": True},
              {"kp": 0.3, "kd": 0.01, "twin_stable": True, "eig_stable": False}]
    fig = region_figure(mask, kp, kd, title="verdicts " * 30, method=method,
                        twin_points=points)
    ax = fig.axes[0]
    handles = {h.get_label(): h for h in ax.get_legend().legend_handles}
    styles = {label: (h.get_marker(), h.get_markerfacecolor() == "none")
              for label, h in handles.items() if label.startswith("twin")}
    assert styles == {"twin stable": ("o", False), "twin stable, in band": ("o", True),
                      "twin unstable": ("X", False), "twin unstable, in band": ("X", True),
                      "twin stable (disagrees)": ("o", False)}
    assert ax.get_ylim()[0] <= 6e-4 and ax.get_ylim()[1] >= 0.1
    assert all(len(line) <= 90 for line in ax.get_title().splitlines())



def test_liftoff_figure_command_default_out_and_shipped_scenarios(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        on_terminal: Callable[..., tuple[object, str]]) -> None:
    from maglev_twin.cli.liftoff_figure import SHIPPED_SCENARIOS

    assert all((SHIPPED_SCENARIOS / f"liftoff_{n}.toml").is_file() for n in GAINS)
    folder = tmp_path / "short"
    folder.mkdir()
    for name, (kp, kd) in GAINS.items():
        (folder / f"liftoff_{name}.toml").write_text(
            f"[simulation]\nduration = 0.002\n[initial]\non_pads = true\n"
            f"[parameters.control.vertical]\nkp = {kp}\nkd = {kd}\n")
    monkeypatch.chdir(tmp_path)
    status, drawn = on_terminal(main, ["liftoff-figure", "--scenarios", str(folder),
                                       "--channel", "z2"])
    assert status == 0
    assert "lift-offs" in drawn and "4/4" in drawn
    out = Path("runs") / "liftoff_figure" / "liftoff_z2.png"
    assert capsys.readouterr().out.strip() == str(out)
    image = imread(out)
    assert image.shape[:2] == (1080, 1400) and np.std(image[..., :3]) > 0.05
    assert [p.name for p in out.parent.iterdir()] == ["liftoff_z2.png"]
    (folder / "liftoff_C.toml").unlink()
    assert main(["liftoff-figure", "--scenarios", str(folder), "--out", "other"]) == 2
    assert "liftoff_C.toml: lift-off scenario not found" in capsys.readouterr().err
    assert not Path("other").exists()
