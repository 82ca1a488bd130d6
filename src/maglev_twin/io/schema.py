"""JSON Schemas (draft 2020-12) of the scenario and sweep TOML formats, for editors.

Both are generated from the validators' own tables: the Specs in the Parameters dataclasses'
field metadata and scenario.py's check tables (_SIM_CHECKS, _MOTOR_CHECKS, _INITIAL_CHECKS,
_EVENT_CHECKS, EVENT_VALUES), so units, ranges and defaults are written once. The validators
stay the authority: cross-field rules (the table's equivalent box, the timestep against the
lags and T_d, the motor's force limit, payloads keeping a positive mass) are not expressible
here and are stated in the descriptions. The sweep head has no table in sweep.py; its four
keys are described here from sweep.py's constants (SWEEP_KEYS, EVALUATIONS, DISTRIBUTIONS).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from enum import StrEnum
from typing import Any

from ..model.parameters import CHANNELS, Gains, Parameters, Spec
from ..sim.faults import CHANNEL_GROUPS, CHANNEL_KINDS
from . import scenario as sc
from . import sweep as sw

DRAFT = "https://json-schema.org/draft/2020-12/schema"
JsonSchema = dict[str, Any]


def value_schema(spec: Spec, default: Any = None) -> JsonSchema:
    """The schema of one value: type, bounds, and a description with its unit and range."""
    out: JsonSchema = {"description": spec.doc}
    if spec.kind == "boolean":
        out["type"] = "boolean"
    elif spec.kind == "choice":
        out["enum"] = [str(c) for c in spec.choices]
        out["description"] += f"; one of {spec.range_text()}"
    else:
        out["description"] += f"; range {spec.range_text()}"
        integer = spec.kind == "integer"
        out["type"] = "integer" if integer else "number"
        out["exclusiveMinimum" if spec.low_open else "minimum"] = (int(spec.low) if integer
                                                                    else spec.low)
        out["maximum"] = int(spec.high) if integer else spec.high
    if default is not None:
        out["default"] = _plain(default)
        out["description"] += f"; default {out['default']}"
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, StrEnum):
        return value.value
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _vector_schema(specs: tuple[Spec, ...], what: str, default: Any = None) -> JsonSchema:
    out: JsonSchema = {
        "type": "array", "description": what, "minItems": len(specs), "maxItems": len(specs),
        "prefixItems": [value_schema(s) for s in specs],
    }
    if default is not None:
        out["default"] = _plain(default)
    return out


def _table_schema(description: str, properties: dict[str, JsonSchema]) -> JsonSchema:
    return {"type": "object", "description": description, "properties": properties,
            "additionalProperties": False}


def _dataclass_schema(obj: Any, description: str, defaults: bool = True) -> JsonSchema:
    """A parameter dataclass instance as a table: its fields' Specs, defaults from `obj`."""
    props: dict[str, JsonSchema] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            props[f.name] = _dataclass_schema(value, (type(value).__doc__ or "").split("\n")[0])
        elif "spec" in f.metadata:
            props[f.name] = value_schema(f.metadata["spec"], value if defaults else None)
    return _table_schema(description, props)


def parameters_schema() -> JsonSchema:
    """[parameters]: overrides of any key of the parameter set (model/parameters.py)."""
    base = Parameters()
    out = _dataclass_schema(base, "overrides of the parameter set (Table 1 defaults); the "
                            "validator also checks that magnets, sensors, delta and the motor "
                            "line lie inside the table's equivalent uniform box, that the "
                            "landing clearance is below the gaps, and that the bias current "
                            "exceeds the weight current")
    channel = _dataclass_schema(Gains(), "gains of this channel only; keys not given take the "
                                "direction's", defaults=False)
    control = out["properties"]["control"]
    control["properties"]["channels"] = _table_schema(
        "per-channel overrides of the direction gains", {c: channel for c in CHANNELS})
    return out


def _simulation_schema() -> JsonSchema:
    defaults = sc.Simulation()
    props = {k: value_schema(spec, getattr(defaults, k)) for k, spec in sc._SIM_CHECKS.items()}
    return _table_schema("run settings; the duration must also be 1..MAX_STEPS timesteps, and "
                         "controller_sample_steps/controller_delay need the digital rate",
                         props)


def _initial_schema() -> JsonSchema:
    defaults = sc.Initial()
    props: dict[str, JsonSchema] = {}
    for key, spec in sc._INITIAL_CHECKS.items():
        default = getattr(defaults, key)
        props[key] = (value_schema(spec, default) if isinstance(spec, Spec) else
                      _vector_schema(spec, "[x, y, z, alpha, beta, omega] offsets from the "
                                     "nominal levitated pose (m, rad), added after on_pads; no "
                                     "magnet may move beyond its pad stop", default))
    return _table_schema("initial state", props)


def _motor_schema() -> JsonSchema:
    settings = sc.MotorSettings()
    move_keys = {f.name for f in dataclasses.fields(settings.move)}
    props = {k: value_schema(spec, getattr(settings.move if k in move_keys else settings, k))
             for k, spec in sc._MOTOR_CHECKS.items()}
    return _table_schema("trapezoidal x move and the linear motor's tracking law; the move "
                         "must end on the pads and need at most "
                         f"{sc.FEEDFORWARD_SHARE:.0%} of force_limit for m amax", props)


def _event_value_schema(form: sc.EventValue, kind: str) -> JsonSchema:
    if form.scalar:
        return value_schema(form.specs[0])
    return _vector_schema(form.specs, f"value of a {kind} event ({sc.EVENT_KINDS[kind]})")


def _event_rules() -> Iterator[JsonSchema]:
    """One if/then rule per event kind: its value, and which of channel, seed and duration it
    takes."""
    for kind, form in sc.EVENT_VALUES.items():
        props: dict[str, Any] = {"value": _event_value_schema(form, kind) if form.specs
                                 else False}
        required = ["value"] if form.specs and form.required else []
        if kind in CHANNEL_KINDS:
            required.append("channel")
        else:
            props["channel"] = False
        if kind != "sensor_noise":
            props["seed"] = False
        if kind == "power_restore":  # an instant: it ends every loss then in force
            props["duration"] = False
        then: JsonSchema = {"properties": props}
        if required:
            then["required"] = required
        yield {"if": {"properties": {"kind": {"const": kind}}}, "then": then}


def _events_schema() -> JsonSchema:
    names = list(CHANNEL_GROUPS)
    channel = {"description": "channels of a sensor, amplifier or current-limit fault",
               "anyOf": [{"enum": names},
                         {"type": "array", "items": {"enum": names}, "minItems": 1}]}
    kinds = ", ".join(f"{k} ({u})" if u else k for k, u in sc.EVENT_KINDS.items())
    props: dict[str, JsonSchema] = {
        "kind": {"description": f"event kind (value unit): {kinds}",
                 "enum": list(sc.EVENT_KINDS)},
        "value": {"description": "value of the event; its form depends on the kind"},
        "detail": {"type": "string", "description": "free text, logged with the event"},
        "channel": channel,
        **{k: value_schema(spec) for k, spec in sc._EVENT_CHECKS.items()},
    }
    item = {"type": "object", "properties": {k: props[k] for k in sc._EVENT_KEYS},
            "required": list(sc._EVENT_REQUIRED), "additionalProperties": False,
            "allOf": list(_event_rules())}
    return {"type": "array", "description": "timed loads and faults ([[events]])",
            "items": item}


def _head_schema() -> JsonSchema:
    return _table_schema("name and description", {
        k: {"type": "string", "description": doc} for k, doc in sc._HEAD_KEYS.items()})


def _law_schema(what: str, gains: bool) -> JsonSchema:
    """A SISO law: num/den (and dt) of a transfer function, or (gains) a PID's kp..td."""
    coeffs = {"type": "array", "items": {"type": "number"}, "minItems": 1}
    props: dict[str, JsonSchema] = {
        "num": {**coeffs, "description": "numerator, descending powers of s (or z with dt)"},
        "den": {**coeffs, "description": "denominator, descending powers of s (or z)"},
        "dt": {"type": "number", "exclusiveMinimum": 0,
               "description": "s: the law is discrete-time with this sample time"},
    }
    if gains:
        props.update(_dataclass_schema(Gains(), "", defaults=False)["properties"])
    return _table_schema(what, props)


def _controller_schema() -> JsonSchema:
    """The [controller] table (io/controller_spec.py)."""
    from ..controllers.controller import ANTI_WINDUP, DISCRETISATIONS, KINDS
    from ..controllers.modal import MODES

    matrix = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
    props: dict[str, JsonSchema] = {
        "kind": {"enum": list(KINDS), "default": "pid",
                 "description": "pid ([parameters.control] gains), modal (a law per mode), "
                                "transfer_function (num/den per direction or channel), "
                                "state_space (6 x 6 MIMO A, B, C, D)"},
        "sample_time": {"type": "number", "exclusiveMinimum": 0,
                        "description": "s: a digital controller at this period, a whole "
                                       "number of physics steps (absent: analog)"},
        "discretisation": {"enum": list(DISCRETISATIONS), "default": "zoh",
                           "description": "how a continuous law runs digitally"},
        "delay": {"type": "boolean", "default": False,
                  "description": "one-sample computation delay (digital only)"},
        "output_limit": {"type": "number", "exclusiveMinimum": 0,
                         "description": "V: |U_out| clip of a digital controller's output"},
        "anti_windup": {"enum": list(ANTI_WINDUP), "default": "conditional",
                        "description": "conditional: integrating states freeze while they "
                                       "push a limited channel further; none"},
        "modes": _table_schema("modal: one law per mode (missing modes use the direction's "
                               "PID)", {m: _law_schema(f"{m} mode law", True) for m in MODES}),
        "vertical": _law_schema("transfer_function: law of the vertical channels", False),
        "lateral": _law_schema("transfer_function: law of the lateral channels", False),
        "channels": _table_schema("transfer_function: one channel's law",
                                  {c: _law_schema(f"law of {c}", False) for c in CHANNELS}),
        "file": {"type": "string", "description": "state_space: .npz with arrays A, B, C, D "
                                                  "(and dt), relative to the scenario"},
        **{k: {**matrix, "description": f"state_space: {k} (6 error inputs e_z1..e_y2, "
                                        f"6 command outputs)"} for k in "ABCD"},
        "dt": {"type": "number", "exclusiveMinimum": 0,
               "description": "state_space: s, the law is discrete-time"},
    }
    return _table_schema("which controller runs (kind and how it is run)", props)


_SECTION_SCHEMAS: dict[str, Callable[[], JsonSchema]] = {
    "scenario": _head_schema,
    "simulation": _simulation_schema,
    "parameters": parameters_schema,
    "initial": _initial_schema,
    "motor": _motor_schema,
    "events": _events_schema,
    "controller": lambda: _controller_schema(),
}


def scenario_schema() -> JsonSchema:
    """The JSON Schema of a scenario file (io/scenario.py), one property per section."""
    return {
        "$schema": DRAFT, "title": "maglev_twin scenario",
        "description": "A maglev_twin scenario (TOML, SI units). Ranges are physical; "
                       "`maglev-twin simulate` checks the cross-field rules too.",
        "type": "object",
        "properties": {name: _SECTION_SCHEMAS[name]() for name in sc._SECTIONS},
        "additionalProperties": False,
    }


def dotted_leaves(schema: JsonSchema, prefix: str = "", pointer: str = ""
                  ) -> Iterator[tuple[str, str, JsonSchema]]:
    """(dotted key, JSON pointer, schema) of every value a sweep can set: the leaves of the
    tables, not the entries of arrays such as [[events]].

    An open table (no properties, e.g. a placeholder) yields (prefix + key + '.*', '', {}).
    """
    for key, sub in schema.get("properties", {}).items():
        here = f"{pointer}/properties/{key}"
        if sub.get("type") == "object":
            if sub.get("properties"):
                yield from dotted_leaves(sub, f"{prefix}{key}.", here)
            else:
                yield f"{prefix}{key}.*", "", {}
        elif sub.get("type") != "array" or "prefixItems" in sub:
            yield f"{prefix}{key}", here, sub


def _keyed(leaves: list[tuple[str, str, JsonSchema]], wrap: Callable[[JsonSchema], JsonSchema]
           ) -> JsonSchema:
    """A table keyed by dotted scenario keys, each value `wrap(a $ref to the leaf's schema)`."""
    props = {k: wrap({"$ref": f"#/$defs/scenario{ptr}"}) for k, ptr, _ in leaves
             if not k.endswith("*")}
    patterns = {"^" + k[:-1].replace(".", r"\."): wrap({}) for k, _, _ in leaves
                if k.endswith("*")}
    return {"type": "object", "minProperties": 1, "properties": props,
            "patternProperties": patterns, "additionalProperties": False}


def _override(schema: JsonSchema, prefix: str) -> JsonSchema:
    return schema | {"description": prefix + schema["description"]}


def _distribution_rules() -> Iterator[JsonSchema]:
    for name, params in sw.DISTRIBUTIONS.items():
        props = {"distribution": {}, **{p: {"type": "number"} for p in params}}
        yield {"if": {"properties": {"distribution": {"const": name}}},
               "then": {"properties": props, "required": list(params),
                        "additionalProperties": False}}


def sweep_schema() -> JsonSchema:
    """The JSON Schema of a sweep file (io/sweep.py): [sweep] plus [grid] or [montecarlo]."""
    scenario = scenario_schema()
    del scenario["$schema"]
    leaves = list(dotted_leaves(scenario))
    head = {
        "scenario": {"type": "string", "description": "scenario file to vary, relative to "
                     "the sweep file"},
        "evaluate": {"type": "array", "items": {"enum": list(sw.EVALUATIONS)}, "minItems": 1,
                     "description": "twin run and/or linear eigenvalue verdict per point",
                     "default": list(sw.EVALUATIONS)},
        "chunk_size": {"type": "integer", "minimum": 1, "default": 4,
                       "description": "points per Dask task and per written chunk"},
        "duration": _override(value_schema(sc._SIM_CHECKS["duration"]),
                              "override of the scenario's simulation.duration: "),
    }
    grid = _keyed(leaves, lambda s: {"type": "array", "minItems": 1, "items": s})
    grid["description"] = "full factorial: dotted scenario key -> list of values"
    numeric = [(k, ptr, s) for k, ptr, s in leaves
               if k.endswith("*") or s.get("type") in ("number", "integer")]
    distribution = {"type": "object", "required": ["distribution"],
                    "properties": {"distribution": {"enum": list(sw.DISTRIBUTIONS)}},
                    "description": ", ".join(f"{d} ({', '.join(p)})"
                                             for d, p in sw.DISTRIBUTIONS.items()),
                    "allOf": list(_distribution_rules())}
    keys = _keyed(numeric, lambda _: {"$ref": "#/$defs/distribution"})
    keys["description"] = "dotted scenario key -> its distribution"
    montecarlo = _table_schema("random samples of the keys", {
        "samples": {"type": "integer", "minimum": 1, "description": "number of points"},
        "seed": {"type": "integer", "description": "numpy default_rng seed", "default": 0},
        "keys": keys,
    })
    montecarlo["required"] = ["samples", "keys"]
    return {
        "$schema": DRAFT, "title": "maglev_twin sweep",
        "description": "A grid or Monte Carlo over scenario keys (TOML). Every point is also "
                       "validated as a scenario before anything runs.",
        "type": "object",
        "properties": {"sweep": _table_schema("what to vary and how to evaluate it",
                                              {k: head[k] for k in sw.SWEEP_KEYS})
                       | {"required": ["scenario"]},
                       "grid": grid, "montecarlo": montecarlo},
        "required": ["sweep"],
        "oneOf": [{"required": ["grid"]}, {"required": ["montecarlo"]}],
        "additionalProperties": False,
        "$defs": {"scenario": scenario, "distribution": distribution},
    }


SCHEMAS: dict[str, Callable[[], JsonSchema]] = {"scenario": scenario_schema,
                                                "sweep": sweep_schema}
"""The formats `maglev-twin schema` prints."""
