"""Physical ranges: every value has one, out of range is one line naming the key (exit 2),
derived checks name the key the user set, and the motor refuses a move beyond its force."""

import dataclasses
import math
from pathlib import Path

import pytest

from maglev_twin.cli.app import main
from maglev_twin.io import scenario as sc
from maglev_twin.io.scenario import load_scenario, scenario_from_dict
from maglev_twin.model.motor import FEEDFORWARD_SHARE, Trapezoid
from maglev_twin.model.parameters import ParameterError, Parameters, Spec

ROOT = Path(__file__).resolve().parents[1]
LIFTOFF = ROOT / "scenarios" / "liftoff.toml"
TRAVERSE = ROOT / "scenarios" / "x_traverse.toml"
MASS = Parameters().table.mass


def _parameter_specs(obj=None, prefix=""):
    obj = obj or Parameters()
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _parameter_specs(value, f"{prefix}{f.name}.")
        elif "spec" in f.metadata:
            yield f"{prefix}{f.name}", f.metadata["spec"], value


def _scenario_specs():
    defaults = {"simulation": sc.Simulation(), "motor": sc.MotorSettings()}
    for key, spec in sc._SIM_CHECKS.items():
        yield f"simulation.{key}", spec, getattr(defaults["simulation"], key)
    for key, spec in sc._MOTOR_CHECKS.items():
        holder = defaults["motor"].move if hasattr(Trapezoid, key) else defaults["motor"]
        yield f"motor.{key}", spec, getattr(holder, key)
    for k, spec in enumerate(sc._POSE_CHECKS):
        yield f"initial.pose[{k}]", spec, 0.0
    for key, spec in sc._EVENT_CHECKS.items():
        yield f"events[].{key}", spec, None
    for kind, form in sc.EVENT_VALUES.items():
        for spec in form.specs:
            yield f"events[].value ({kind})", spec, None


ALL_SPECS = [*_parameter_specs(), *_scenario_specs()]


@pytest.mark.parametrize(("key", "spec", "default"), ALL_SPECS, ids=[s[0] for s in ALL_SPECS])
def test_every_value_has_a_finite_stated_range(key: str, spec: Spec, default) -> None:
    assert spec.doc
    if spec.kind in ("number", "integer"):
        assert math.isfinite(spec.low) and math.isfinite(spec.high) and spec.low < spec.high
        assert spec.range_text().startswith(("[", "("))
        if default is not None:  # the default is inside its own range
            assert spec.check(key, default) == default


def test_range_text_and_messages() -> None:
    mass = Spec("kg", "m", 0.1, 1000.0)
    assert mass.range_text() == "[0.1, 1000] kg"
    assert Spec("A", "i", 0.0, 100.0, low_open=True).range_text() == "(0, 100] A"
    assert Spec("1", "n", 1, 2**63 - 1, kind="integer").range_text() == \
        "[1, 9223372036854775807]"
    for value, needle in ((1e-30, "must be in [0.1, 1000] kg, got 1e-30"),
                          (math.inf, "must be finite"), (True, "expected a number"),
                          ("5", "expected a number")):
        with pytest.raises(ParameterError, match=r"^table\.mass: ") as err:
            mass.check("table.mass", value)
        assert needle in str(err.value)
    assert mass.check("table.mass", 1000) == 1000.0 and mass.check("table.mass", 0.1) == 0.1
    with pytest.raises(ParameterError, match=r"must be in \(0, 100\] A, got 0"):
        Spec("A", "i", 0.0, 100.0, low_open=True).check("i", 0)


def refused(sets: list[str], path: Path = LIFTOFF) -> str:
    """The one-line ParameterError of loading `path` with `--set` overrides `sets`."""
    with pytest.raises(ParameterError) as err:
        load_scenario(path, sets)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path} (with --set/--duration): ")
    return message


OUT_OF_RANGE = [
    ("parameters.table.mass=1e-30", "parameters.table.mass: must be in [0.1, 1000] kg"),
    ("parameters.table.mass=1e30", "parameters.table.mass: must be in [0.1, 1000] kg"),
    ("parameters.control.vertical.kp=1e300", "parameters.control.vertical.kp: must be in"),
    ("parameters.control.lateral.ki=-1", "control.lateral.ki: must be in [0, 100000] 1/s"),
    ("parameters.control.channels.z2.kd=100", "parameters.control.channels.z2.kd: must be in"),
    ("parameters.control.vertical.td=1e-300", "parameters.control.vertical.td: must be in"),
    ("parameters.magnet.current_limit=1e9", "parameters.magnet.current_limit: must be in"),
    ("parameters.geometry.delta=1e200", "parameters.geometry.delta: must be in [-1, 1] m"),
    ("simulation=5", "simulation: expected a table, got 5"),
    ("parameters=5", "parameters: expected a table, got 5"),
    ("simulation.log_interval=0", "simulation.log_interval: must be in [1, 200000000], got 0"),
    ("simulation.log_interval=1e3", "simulation.log_interval: expected an integer"),
    ("simulation.controller_sample_steps=10000000", "simulation.controller_sample_steps"),
    ("simulation.timestep=1e-12", "simulation.timestep: must be in [1e-08, 5e-05] s"),
    ("simulation.duration=1e5", "simulation.duration: must be in (0, 10000] s"),
    ("initial.pose=[1e200,0,0,0,0,0]", "initial.pose[0]: must be in [-0.4, 0.4] m"),
    ("initial.pose=[0,0,0,1,0,0]", "initial.pose[3]: must be in [-0.1, 0.1] rad"),
    ("motor.vmax=inf", "motor.vmax: must be finite"),
    ("motor.amax=1e5", "motor.amax: must be in (0, 1000] m/s^2, got 100000.0"),
    ("motor.start=1e303", "motor.start: must be in [0, 10000] s"),
    ("events=[{time=1e303,kind='force',value=[0,0,1]}]", "events[0].time: must be in [0, 1"),
    ("events=[{time=9999,kind='power_loss',duration=1e303}]", "events[0].duration: must be in"),
    ("events=[{time=0.01,kind='force',value=[0,0,1e12],duration=1e-3}]",
     "events[0].value[2]: must be in [-10000, 10000] N, got 1000000000000.0"),
    ("events=[{time=0.01,kind='torque',value=[-1e12,0,0]}]", "events[0].value[0]: must be in"),
    ("events=[{time=0.01,kind='payload',value=[1.0,1e200,0,0]}]",
     "events[0].value[1]: must be in [-1, 1] m"),
    ("events=[{time=0.01,kind='payload',value=[1e6,0,0,0]}]",
     "events[0].value[0]: must be in [-1000, 1000] kg"),
    ("events=[{time=0.01,kind='sensor_noise',channel='z1',value=1.0}]",
     "events[0].value: must be in [0, 0.001] m"),
    ("events=[{time=0.01,kind='sensor_bias',channel='y1',value=-1.0}]", "events[0].value"),
    ("events=[{time=0.01,kind='amplifier_gain',channel='all',value=1e9}]",
     "events[0].value: must be in [0, 100]"),
    ("events=[{time=0.01,kind='current_limit',channel='z1',value=1e9}]",
     "events[0].value: must be in (0, 100] A"),
    ("events=[{time=0.01,kind='sensor_noise',channel='z1',value=1e-7,seed=-1}]",
     "events[0].seed: must be in [0, 9223372036854775807], got -1"),
]


@pytest.mark.parametrize(("setting", "needle"), OUT_OF_RANGE, ids=[c[0] for c in OUT_OF_RANGE])
def test_out_of_range_is_one_line_naming_the_key(setting: str, needle: str) -> None:
    message = refused([setting])
    assert needle in message, message


def test_cli_refuses_out_of_range_values_before_any_work(capsys, tmp_path) -> None:
    """Through `main`: exit 2, one line naming the key, no output folder or recording."""
    cases = [(["--set", "parameters.table.mass=1e-30"], "parameters.table.mass: must be in"),
             (["--set", "simulation=5"], "simulation: expected a table, got 5"),
             (["--set", "motor={distance=0.02,amax=1e5}"], "motor.amax: must be in"),
             (["--duration", "1e5"], "simulation.duration: must be in (0, 10000] s")]
    cases += [(["--rrd-rate", rate], "--rrd-rate: must be > 0")  # inf: every sample
              for rate in ("nan", "0", "-5")]
    out, rrd = tmp_path / "out", tmp_path / "r.rrd"
    for args, needle in cases:
        status = main(["simulate", str(LIFTOFF), *args, "--rrd", str(rrd), "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2 and len(err) == 1 and err[0].startswith("maglev-twin: error: ")
        assert needle in err[0], err[0]
        assert not out.exists() and not rrd.exists()


DERIVED = [
    (["parameters.table.mass=30"], "parameters.table.mass: magnet at y = 0.0623 m lies "
                                   "outside the table"),
    (["parameters.electronics.sensor_time_constant=5e-6"],
     "parameters.electronics.sensor_time_constant: timestep 2e-06 s does not resolve"),
    (["simulation.timestep=1e-5"], "simulation.timestep: timestep 1e-05 s does not resolve"),
    (["parameters.control.vertical.td=1e-7"],
     "parameters.control.vertical.td: T_d = 1e-07 s on channel z1 is shorter than "
     "timestep/10 = 2e-07 s"),
    (["parameters.control.channels.y2.td=1e-7"], "parameters.control.channels.y2.td: T_d"),
    (["simulation.timestep=5e-6", "parameters.control.lateral.td=4e-7"],
     "parameters.control.lateral.td/simulation.timestep: T_d = 4e-07 s on channel y1"),
    (["simulation.duration=1e-7"], "simulation.duration: 1e-07 s at 2e-06 s is 0 steps"),
    (["initial.on_pads=false", "initial.pose=[0,0,1e-3,0,0,0]"],
     "initial.pose: the offset moves magnet z1 0.001 m, beyond its pad stop at 0.0002 m"),
    (["initial.on_pads=false", "initial.pose=[0,0,0,0.01,0,0]"],
     "initial.pose: the offset moves magnet z1"),
    # on the pads (liftoff.toml's start), an offset counts from the seated pose: down or
    # tilted, it starts through the pads (a run would end "unstable" at t = 0)
    (["initial.pose=[0,0,-1.5e-4,0,0,0]"], "initial.pose/initial.on_pads: the offset from its "
     "seat on the lower pads (initial.on_pads) moves magnet z1 -0.0003501 m, beyond its pad "
     "stop"),
    (["initial.pose=[0,1e-5,0,3e-4,-3e-4,2e-3]"], "seat on the lower pads (initial.on_pads) "
                                                  "moves magnet z2 -0.000228735 m"),
    # the seat's depth is allowed the vertical points, downwards, and nothing else
    (["initial.pose=[0,2.00005e-4,0,0,0,0]"], "moves magnet y1 0.000200005 m, beyond its pad "
                                              "stop at 0.0002 m"),
    (["initial.pose=[0.3,0,0,0,0,0]", "motor.distance=0.2"],
     "motor.distance/initial.pose: the move ends at x = 0.5 m, off the pads"),
]


@pytest.mark.parametrize(("sets", "needle"), DERIVED, ids=[" ".join(c[0]) for c in DERIVED])
def test_derived_checks_name_the_key_the_user_set(sets: list[str], needle: str) -> None:
    message = refused(sets)
    assert needle in message, message


def _with_motor(**motor) -> dict:
    return {"motor": {"distance": 0.02, **motor}}


def test_motor_refuses_a_move_beyond_its_force_limit() -> None:
    # amax = 100 m/s^2 needs 1150 N of feedforward against 80 % of the 200 N default limit
    with pytest.raises(ParameterError, match=r"^<s>: motor\.amax: the move needs m amax = 11\.4985 "
                       r"kg x 100 m/s\^2 = 1150 N .* more than 80% of the force limit 200 N "
                       r"\(160 N"):
        scenario_from_dict(_with_motor(amax=100.0), "<s>")
    # the same move with a 2 kN motor is fine; so is any amax without a move
    assert scenario_from_dict(_with_motor(amax=100.0, force_limit=2000.0)).motor.force_limit \
        == 2000.0
    assert scenario_from_dict({"motor": {"amax": 1000.0}}).motor.move.amax == 1000.0
    # just inside and just outside the share of the limit
    edge = FEEDFORWARD_SHARE * 200.0 / MASS
    scenario_from_dict(_with_motor(amax=edge * (1 - 1e-9)))
    with pytest.raises(ParameterError, match=r"^<scenario>: motor\.amax: "):
        scenario_from_dict(_with_motor(amax=edge * (1 + 1e-9)))


def test_motor_force_check_names_the_limit_the_mass_and_counts_payloads() -> None:
    with pytest.raises(ParameterError, match=r": motor\.amax/motor\.force_limit: .* = 23 N"):
        scenario_from_dict(_with_motor(amax=2.0, force_limit=20.0))
    with pytest.raises(ParameterError, match=r": motor\.force_limit: .* 11\.4985 kg x 1 m/s"):
        scenario_from_dict({"motor": {"distance": 0.02, "force_limit": 10.0}})  # default amax
    heavier = {"parameters": {"table": {"mass": 14.0, "inertia_x": 0.065, "inertia_y": 0.08,
                                        "inertia_z": 0.08}}}
    with pytest.raises(ParameterError, match=r"motor\.amax/parameters\.table\.mass: .* = 168 N"):
        scenario_from_dict(_with_motor(amax=12.0) | heavier)
    scenario_from_dict(_with_motor(amax=11.0) | heavier)
    # 10 m/s^2 carries the bare table (115 N) but not the table with a 5 kg payload (165 N)
    scenario_from_dict(_with_motor(amax=10.0))
    payload = {"events": [{"time": 0.02, "kind": "payload", "value": [5.0, 0.0, 0.0, 0.0]}]}
    with pytest.raises(ParameterError, match=r"m amax = 16\.4986 kg x 10 m/s\^2 = 165 N"):
        scenario_from_dict(_with_motor(amax=10.0) | payload)


def test_shipped_move_is_within_the_limit() -> None:
    assert load_scenario(TRAVERSE).motor.force_limit == 200.0
    message = refused(["motor.force_limit=25"], TRAVERSE)
    assert "motor.force_limit: the move needs m amax = 11.4985 kg x 2 m/s^2 = 23 N" in message
    assert Trapezoid(0.02, 0.1, 2.0).feedforward_force(MASS) == pytest.approx(2.0 * MASS)
    assert Trapezoid(0.0, 0.1, 2.0).feedforward_force(MASS) == 0.0


def test_values_at_the_bounds_are_accepted() -> None:
    s = scenario_from_dict({
        "parameters": {"control": {"vertical": {"kp": 1e4, "kd": 10.0, "ki": 1e5},
                                   "lateral": {"kp": 0.0, "ki": 0.0, "kd": 0.0}}},
        "events": [{"time": 0.0, "kind": "force", "value": [1e4, -1e4, 1e4]},
                   {"time": 1e4, "kind": "torque", "value": [1e3, 0.0, -1e3], "duration": 1e4},
                   {"time": 0.01, "kind": "current_limit", "channel": "all", "value": 100.0}],
        "initial": {"pose": [0.4, 0.0, 0.0, 0.0, 0.0, 0.0]},
    })
    assert s.params.control.vertical.kp == 1e4 and s.events[-1].time == 1e4
