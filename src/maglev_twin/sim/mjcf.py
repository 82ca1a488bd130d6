"""The MuJoCo model: models/maglev_table.xml, with every value applied from the parameters.

The XML holds the structure (names, geom types, colours, actuator transmissions); at load,
:func:`build_spec` overwrites every physical value in it (mass, inertia, CoM offset, site,
skid and pad positions, gravity, timestep, contact stiffness, actuator axes) from
:class:`~maglev_twin.parameters.Parameters` and :func:`~maglev_twin.geometry.build_geometry`.
The committed XML is :func:`export` of the default parameters (a test keeps it in sync), so it
loads in stock MuJoCo yet is not a second source of numbers.

Frames: the table body's origin is the plane of magnets and sensors (a height delta below the
CoM, so the inertial frame sits at +delta); in the nominal levitated pose that plane is at world
height STATOR_HEIGHT, every gap is nominal and the body is not rotated. Landing pads are strips
along x (the backup bearings): below, above and beside the table's skids, placed so that a skid
touches its pad when the gap at its magnet has closed to `geometry.landing_clearance`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from ..model.geometry import build_geometry
from ..model.parameters import CHANNELS, LATERAL, VERTICAL, Parameters

MODEL_PATH = Path(__file__).resolve().parents[3] / "models" / "maglev_table.xml"
DEFAULT_TIMESTEP = 2e-6
"""Default physics step (s); see the README for the dt-halving measurement that set it."""
STATOR_HEIGHT = 0.25
"""World height (m) of the magnet plane in the nominal pose (layout only, no physics)."""
RAIL_HALF_LENGTH = 0.5
"""Half length (m) of the rails and pad strips along x: the travel range."""
PAD_HALF = 0.003
"""Half thickness (m) of a pad strip."""
SKID_RADIUS = 0.002
"""Radius (m) of the table's contact spheres (skids), centred on the magnet points."""
PAD_SOLREF = (0.0001, 1.0)
"""Contact (timeconst s, damping ratio) of pads and skids. STACK_NOTES' (0.0005, 1) lets the
magnets, still powered and pulling about 800 N into the pads (a stuck sensor), sink the skids
more than 20 µm; 0.1 ms keeps that to a few µm, like a real backup bearing."""
CONTACT_ALLOWANCE = 2e-5
"""Penetration (m) beyond a pad that the twin treats as a failed simulation."""

MAGNET_SITES = tuple(f"magnet_{c}" for c in CHANNELS)
SENSOR_SITES = tuple(f"sensor_{c}" for c in CHANNELS)
SKIDS = tuple(f"skid_{c}" for c in CHANNELS)
PAIR_ACTUATORS = tuple(f"pair_{c}" for c in CHANNELS)
MOTOR_ACTUATOR = "motor_x"
MOTOR_SITE = "motor"
TABLE_BODY = "table"
PADS = ("pad_low_left", "pad_low_right", "pad_high_left", "pad_high_right",
        "pad_side_pos", "pad_side_neg")


def stop_distance(p: Parameters) -> np.ndarray:
    """Travel (m) of each pair point from nominal until its skid touches a pad: g0 - clearance."""
    return p.channel_arrays()["gap"] - p.geometry.landing_clearance


SEAT_DEPTH = 1e-7
"""Depth (m) a table starting on its pads is placed into them (about its static sink), so
that the contact exists from t = 0."""


def start_pose(p: Parameters, pose: Sequence[float], on_pads: bool) -> np.ndarray:
    """The pose [x, y, z, alpha, beta, omega] (m, rad from nominal) a run starts at: `pose`,
    lowered first onto the lower pads (SEAT_DEPTH into them) if on_pads."""
    out = np.array(pose, dtype=float)
    if on_pads:
        out[2] -= stop_distance(p)[VERTICAL].min() + SEAT_DEPTH
    return out


def build_spec(p: Parameters, timestep: float = DEFAULT_TIMESTEP,
               path: Path = MODEL_PATH) -> mujoco.MjSpec:
    """Load the XML and apply the parameters' values; returns the (uncompiled) spec."""
    spec = mujoco.MjSpec.from_file(str(path))
    geo = build_geometry(p)
    t = p.table
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.gravity = [0.0, 0.0, -t.gravity]
    body = spec.body(TABLE_BODY)
    body.pos = [0.0, 0.0, STATOR_HEIGHT]
    body.explicitinertial = True
    body.simple = 0  # not 'simple': payload faults move the CoM off the body frame
    body.mass = t.mass
    body.ipos = [0.0, 0.0, p.geometry.delta]
    body.inertia = [t.inertia_x, t.inertia_y, t.inertia_z]
    box = spec.geom("table_box")
    box.pos = [0.0, 0.0, p.geometry.delta]
    box.size = list(geo.half_extents)
    plane = np.array([0.0, 0.0, p.geometry.delta])  # CoM frame -> body frame offset
    for k in range(len(CHANNELS)):
        spec.site(MAGNET_SITES[k]).pos = list(geo.magnet_positions[k] + plane)
        spec.site(SENSOR_SITES[k]).pos = list(geo.sensor_positions[k] + plane)
        skid = spec.geom(SKIDS[k])
        skid.pos = list(geo.magnet_positions[k] + plane)
        skid.size = [SKID_RADIUS, 0.0, 0.0]
        skid.solref = list(PAD_SOLREF)
        spec.actuator(PAIR_ACTUATORS[k]).gear = [*geo.axes[k], 0.0, 0.0, 0.0]
    spec.site(MOTOR_SITE).pos = list(geo.motor_position + plane)
    spec.actuator(MOTOR_ACTUATOR).gear = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    _place_pads(spec, p)
    return spec


def _place_pads(spec: mujoco.MjSpec, p: Parameters) -> None:
    """Pad strips along x at the skid rows, one skid radius plus the stop distance away."""
    stop = stop_distance(p)
    b = p.geometry.b
    z_v = stop[VERTICAL].min() + SKID_RADIUS + PAD_HALF
    y_l = stop[LATERAL].min() + SKID_RADIUS + PAD_HALF
    size = [RAIL_HALF_LENGTH, PAD_HALF, PAD_HALF]
    centres = {
        "pad_low_left": (-b, -z_v), "pad_low_right": (b, -z_v),
        "pad_high_left": (-b, z_v), "pad_high_right": (b, z_v),
        "pad_side_pos": (y_l, 0.0), "pad_side_neg": (-y_l, 0.0),
    }
    for name, (y, dz) in centres.items():
        pad = spec.geom(name)
        pad.pos = [0.0, y, STATOR_HEIGHT + dz]
        pad.size = size
        pad.solref = list(PAD_SOLREF)
    rail_z = STATOR_HEIGHT + z_v + 2 * PAD_HALF + 0.01
    for name, y in (("rail_left", -b), ("rail_right", b), ("rail_center", 0.0)):
        rail = spec.geom(name)
        rail.pos = [0.0, y, rail_z]
        rail.size = [RAIL_HALF_LENGTH, 0.01, 0.01]


def build_model(p: Parameters, timestep: float = DEFAULT_TIMESTEP) -> mujoco.MjModel:
    """Compiled model for parameters `p` and physics step `timestep` (s)."""
    return build_spec(p, timestep).compile()


def export(p: Parameters | None = None, timestep: float = DEFAULT_TIMESTEP) -> str:
    """MJCF text of the model for `p` (default parameters: the committed models/ file)."""
    spec = build_spec(p or Parameters(), timestep)
    spec.compile()
    return spec.to_xml()


def write_model_file(path: Path = MODEL_PATH) -> Path:
    """Regenerate the committed XML from the default parameters."""
    text = export()
    path.write_text(text)
    return path
