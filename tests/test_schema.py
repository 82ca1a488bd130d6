"""The published JSON Schemas: valid draft 2020-12, every shipped file passes, bad ones fail,
and they agree with the validator because both read the same Specs."""

import json
import tomllib
from pathlib import Path

import jsonschema
import pytest

from maglev_twin.cli.app import COMMANDS
from maglev_twin.cli.schema import register
from maglev_twin.io import scenario as sc
from maglev_twin.io import schema
from maglev_twin.io.scenario import scenario_from_dict, set_dotted
from maglev_twin.model.parameters import ParameterError

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = sorted((ROOT / "scenarios" / "sweeps").glob("*.toml"))
SCENARIOS = sorted(p for p in (ROOT / "scenarios").rglob("*.toml") if p.parent.name != "sweeps")
SCENARIO = jsonschema.Draft202012Validator(schema.scenario_schema())
SWEEP = jsonschema.Draft202012Validator(schema.sweep_schema())


def errors(validator: jsonschema.Draft202012Validator, data: dict) -> list[str]:
    return [f"{e.json_path}: {e.message}" for e in validator.iter_errors(data)]


def test_schemas_are_valid_draft_2020_12() -> None:
    for make in schema.SCHEMAS.values():
        document = make()
        assert document["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(document)
        json.dumps(document, allow_nan=False)  # no inf/nan bounds leak into the JSON


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_scenario_passes(path: Path) -> None:
    assert errors(SCENARIO, tomllib.loads(path.read_text())) == []


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_every_shipped_sweep_passes(path: Path) -> None:
    assert errors(SWEEP, tomllib.loads(path.read_text())) == []


BAD_SCENARIOS = [
    ({"parameters": {"table": {"mass": 1e-30}}}, "$.parameters.table.mass"),
    ({"parameters": {"tabel": {}}}, "$.parameters"),
    ({"parameters": {"control": {"channels": {"z9": {"kp": 1.0}}}}}, "$.parameters.control"),
    ({"parameters": {"control": {"vertical": {"kp": 1e300}}}},
     "$.parameters.control.vertical.kp"),
    ({"simulation": 5}, "$.simulation"),
    ({"simulation": {"timstep": 1e-6}}, "$.simulation"),
    ({"simulation": {"force_law": "cubic"}}, "$.simulation.force_law"),
    ({"simulation": {"log_interval": 2.5}}, "$.simulation.log_interval"),
    ({"initial": {"pose": [0, 0, 0]}}, "$.initial.pose"),
    ({"motor": {"amax": 1e5}}, "$.motor.amax"),
    ({"events": [{"time": 1e303, "kind": "force", "value": [0, 0, 1]}]}, "$.events[0].time"),
    ({"events": [{"time": 0.1, "kind": "force", "value": [0, 0, 1e12]}]},
     "$.events[0].value[2]"),
    ({"events": [{"time": 0.1, "kind": "payload", "value": [1, 1e200, 0, 0]}]},
     "$.events[0].value[1]"),
    ({"events": [{"time": 0.1, "kind": "force"}]}, "$.events[0]"),  # value missing
    ({"events": [{"time": 0.1, "kind": "power_loss", "value": 3}]}, "$.events[0]"),
    ({"events": [{"time": 0.1, "kind": "sensor_bias", "value": 1e-5}]}, "$.events[0]"),
    ({"events": [{"time": 0.1, "kind": "force", "value": [0, 0, 1], "channel": "z1"}]},
     "$.events[0]"),
    ({"events": [{"time": 0.1, "kind": "sensor_dropout", "channel": "z1", "value": "lost"}]},
     "$.events[0]"),
    ({"events": [{"time": 0.1, "kind": "hammer"}]}, "$.events[0].kind"),
    ({"events": [{"time": 0.1, "kind": "power_restore", "duration": 0.01}]}, "$.events[0]"),
    ({"controler": {}}, "$: Additional properties"),
]


@pytest.mark.parametrize(("data", "where"), BAD_SCENARIOS, ids=[c[1] for c in BAD_SCENARIOS])
def test_bad_scenarios_fail_the_schema_and_the_validator(data: dict, where: str) -> None:
    found = errors(SCENARIO, data)
    assert any(e.startswith(where) for e in found), found
    with pytest.raises(ParameterError):
        scenario_from_dict(data)


def _scalar_leaves() -> list[tuple[str, dict]]:
    return [(key, leaf) for key, _, leaf in schema.dotted_leaves(schema.scenario_schema())
            if "maximum" in leaf]


@pytest.mark.parametrize(("key", "leaf"), _scalar_leaves(), ids=[k for k, _ in _scalar_leaves()])
def test_schema_bounds_are_the_validators(key: str, leaf: dict) -> None:
    """Just outside either bound: the schema and the validator both refuse, naming the key;
    at the bound the schema accepts (the validator may add a cross-field rule)."""
    low = leaf.get("minimum", leaf.get("exclusiveMinimum"))
    high = leaf["maximum"]
    step = max(1.0, abs(high))
    outside = [high + step, low - step] + (["text"] if leaf["type"] == "number" else [0.5])
    for value in outside:
        data: dict = {}
        set_dotted(data, key.split("."), int(value) if leaf["type"] == "integer"
                   and isinstance(value, float) and value.is_integer() else value)
        assert errors(SCENARIO, data), (key, value)
        with pytest.raises(ParameterError, match=rf"^<scenario>: {key.replace('.', '[.]')}: "):
            scenario_from_dict(data)
    assert f"{high:g}" in leaf["description"] or str(int(high)) in leaf["description"]
    data = {}
    set_dotted(data, key.split("."), high)
    assert errors(SCENARIO, data) == []


def test_schema_states_units_ranges_and_defaults() -> None:
    table = schema.scenario_schema()["properties"]["parameters"]["properties"]["table"]
    mass = table["properties"]["mass"]
    assert (mass["minimum"], mass["maximum"], mass["default"]) == (0.1, 1000.0, 11.49855)
    assert "range [0.1, 1000] kg" in mass["description"]
    td = schema.scenario_schema()["properties"]["parameters"]["properties"]["control"][
        "properties"]["vertical"]["properties"]["td"]
    assert "range [1e-08, 1] s" in td["description"] and "timestep/10" in td["description"]
    motor = schema.scenario_schema()["properties"]["motor"]
    assert motor["properties"]["force_limit"]["default"] == 200.0
    assert "80%" in motor["description"]


def test_sections_and_event_kinds_are_covered() -> None:
    """Every validator section has a schema (the [controller] placeholder included, once the
    section exists), and every event kind a value form."""
    assert set(sc._SECTIONS) <= set(schema._SECTION_SCHEMAS)
    assert set(schema.scenario_schema()["properties"]) == set(sc._SECTIONS)
    assert set(sc.EVENT_VALUES) == set(sc.EVENT_KINDS)


def test_sensor_dropout_choices_are_the_validators() -> None:
    (mode,) = sc.EVENT_VALUES["sensor_dropout"].specs
    for value in mode.choices:
        event = {"time": 0.01, "kind": "sensor_dropout", "channel": "z1", "value": value}
        assert scenario_from_dict({"events": [event]}).events[0].mode == value
        assert errors(SCENARIO, {"events": [event]}) == []


BAD_SWEEPS = [
    {"grid": {"parameters.control.vertical.kp": [1.0]}},  # no [sweep]
    {"sweep": {"scenario": "s.toml"}},  # neither grid nor montecarlo
    {"sweep": {"scenario": "s.toml"}, "grid": {"parameters.table.mas": [1.0]}},
    {"sweep": {"scenario": "s.toml"}, "grid": {"parameters.table.mass": [1e-30]}},
    {"sweep": {"scenario": "s.toml"}, "grid": {"parameters.table.mass": []}},
    {"sweep": {"scenario": "s.toml", "evaluate": ["twin", "guess"]},
     "grid": {"parameters.table.mass": [10.0]}},
    {"sweep": {"scenario": "s.toml", "chunk_size": 0}, "grid": {"parameters.table.mass": [10.0]}},
    {"sweep": {"scenario": "s.toml"}, "montecarlo": {"samples": 4, "keys": {
        "parameters.table.mass": {"distribution": "gamma", "mean": 1.0, "std": 0.1}}}},
    {"sweep": {"scenario": "s.toml"}, "montecarlo": {"samples": 4, "keys": {
        "parameters.table.mass": {"distribution": "normal", "low": 1.0, "high": 2.0}}}},
    {"sweep": {"scenario": "s.toml"}, "montecarlo": {"samples": 4, "keys": {
        "simulation.force_law": {"distribution": "uniform", "low": 1.0, "high": 2.0}}}},
]


@pytest.mark.parametrize("data", BAD_SWEEPS, ids=range(len(BAD_SWEEPS)))
def test_bad_sweeps_fail_the_schema(data: dict) -> None:
    assert errors(SWEEP, data)


def test_grid_keys_reach_every_scenario_leaf() -> None:
    grid = schema.sweep_schema()["properties"]["grid"]["properties"]
    assert "parameters.control.channels.z3.td" in grid and "initial.pose" in grid
    assert "simulation.force_law" in grid and not any(k.startswith("events") for k in grid)
    good = {"sweep": {"scenario": "s.toml", "duration": 0.02},
            "grid": {"simulation.force_law": ["linear", "nonlinear"],
                     "initial.pose": [[0, 0, 1e-5, 0, 0, 0]]}}
    assert errors(SWEEP, good) == []


def test_schema_command_prints_json(capsys) -> None:
    import argparse

    assert "schema" in COMMANDS
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    for fmt, title in (([], "maglev_twin scenario"), (["sweep"], "maglev_twin sweep")):
        args = parser.parse_args(["schema", *fmt])
        assert args.run(args) == 0
        assert json.loads(capsys.readouterr().out)["title"] == title
