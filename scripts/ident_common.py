"""What the offline identification studies share: the issue's perturbed machine (mass +10 %,
T_a +20 %, T_s -15 %, delta = 5 mm, z1 sensor gain -5 %) and its disturbance loads."""

from maglev_twin.io.scenario import set_dotted

M0, TA0, TS0 = 11.49855, 6.3e-5, 3.1e-5
TRUE = {"table.mass": 1.1 * M0, "electronics.amplifier_time_constant": 1.2 * TA0,
        "electronics.sensor_time_constant": 0.85 * TS0, "geometry.delta": 5e-3,
        "electronics.sensor_scale.z1": 0.95}
LOADS = [{"time": 0.001, "kind": "torque", "value": [5.0, 5.0, 0.0], "duration": 1e-3},
         {"time": 0.006, "kind": "force", "value": [0.0, 50.0, 0.0], "duration": 1e-3}]


def nested(values: dict[str, float]) -> dict:
    """{'a.b': v} -> {'a': {'b': v}}."""
    out: dict = {}
    for key, v in values.items():
        set_dotted(out, key.split("."), v)
    return out
