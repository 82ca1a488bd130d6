"""Modal (decoupled) control: sensors -> rigid-body coordinates -> one law per mode -> magnets.

Mode coordinates are the rigid pose expressed as displacements at the magnets, r = L q with
q = [y, z, alpha, beta, omega] and L = diag(1, 1, b, a, a) (m per m or rad), in MODES order
(heave z, roll b alpha, pitch a beta, lateral y, yaw a omega). The mode errors come from the six
channel errors through the exact sensor map of the geometry (any delta, sensors inboard at a1):
e_r = pinv(H_s L^-1) e, so a rigid motion is read without the a1/a shortfall of a
decentralised loop. Each mode has its own SISO law (a PID or any LTI). The mode commands go back
to the channels through the magnet map: U_out = T_out c with T_out = pinv((H L^-1)^T) N, N =
diag(4, 4, 4, 2, 2), the minimum-norm channel commands whose generalised force is that of a
unit command on every pair of the mode (for delta = 0, T_out's columns are the +-1 patterns of
each mode, so a mode PID with a direction's gains acts on a rigid motion as the decentralised
PID does at the magnets).

The warp combination z1 - z2 - z3 + z4: the pseudo-inverse ignores the warp of the readings
(no rigid motion makes it) and T_out never commands warp currents (they make no wrench). With
no warp integrator there is no structural zero: the amplifiers' warp current is a stable lag
at -1/T_a, and a sensor offset with a warp component no longer winds four integrators up
against each other (it is ignored, and the rigid pose carries the rest of the offset).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg

from ..model.geometry import SUSPENDED, build_geometry
from ..model.parameters import CHANNELS, MODE_DIRECTION, MODES, Gains, ParameterError, Parameters
from .controller import Block, Controller, ModalStructure, lti_block, pid_block

if TYPE_CHECKING:
    import control

_POSE_OF_MODE = {"heave": 1, "roll": 2, "pitch": 3, "lateral": 0, "yaw": 4}
"""Index of each mode's coordinate within the suspended pose [y, z, alpha, beta, omega]."""
PAIRS_PER_MODE = {"heave": 4, "roll": 4, "pitch": 4, "lateral": 2, "yaw": 2}


def mode_maps(p: Parameters) -> tuple[np.ndarray, np.ndarray]:
    """(T_in 5 x 6, T_out 6 x 5): channel errors -> mode errors, mode commands -> channels."""
    geo = build_geometry(p)
    g = p.geometry
    arm = np.array([1.0, 1.0, g.b, g.a, g.a])  # lever of y, z, alpha, beta, omega (m)
    order = [_POSE_OF_MODE[m] for m in MODES]
    hs = geo.sensor_map[:, SUSPENDED][:, order] / arm[order]
    hm = geo.magnet_map[:, SUSPENDED][:, order] / arm[order]
    t_in = np.linalg.pinv(hs)
    t_out = np.linalg.pinv(hm.T) @ np.diag([PAIRS_PER_MODE[m] for m in MODES])
    return t_in, t_out


def modal(p: Parameters, laws: Mapping[str, Gains | control.LTI], **options: Any
          ) -> Controller:
    """The modal controller for parameters `p` with one law per mode (MODES keys): a Gains
    (PID, units as the channel PID's: kp V/V, ki 1/s, kd s, td s) or any SISO python-control
    LTI. Modes not given use their direction's PID from p.control."""
    unknown = sorted(set(laws) - set(MODES))
    if unknown:
        raise ParameterError(f"controller.modes.{unknown[0]}: unknown mode "
                             f"(valid: {', '.join(MODES)})")
    blocks: list[Block] = []
    gains: dict[str, Gains] = {}
    for m in MODES:
        law = laws.get(m, getattr(p.control, MODE_DIRECTION[m]))
        if isinstance(law, Gains):
            blocks.append(pid_block(law, None, m))
            gains[m] = law
        else:
            blk = lti_block(law, (0,), m)
            blocks.append(Block(blk.source, (), blk.integrating))
    t_in, t_out = mode_maps(p)
    mats = [b.matrices() for b in blocks]
    a = scipy.linalg.block_diag(*[x[0] for x in mats])
    b = scipy.linalg.block_diag(*[x[1] for x in mats]) @ t_in
    c = t_out @ scipy.linalg.block_diag(*[x[2] for x in mats])
    d = t_out @ np.diag([float(x[3][0, 0]) for x in mats]) @ t_in
    dts = {blk.dt for blk in blocks}
    if len(dts) > 1:
        raise ParameterError("controller.modes: all mode laws must share one sample time")
    dt = dts.pop()
    states = [s for blk in blocks for s in blk.state_labels]
    import control

    sys = control.ss(a, b, c, d, dt, inputs=[f"e_{ch}" for ch in CHANNELS],
                     outputs=[f"uout_{ch}" for ch in CHANNELS], states=states, name="modal")
    flags = tuple(f for blk in blocks for f in blk.integrating)
    if dt and "sample_time" not in options:
        options["sample_time"] = dt
    structure = ModalStructure(t_in, t_out, tuple(blocks))
    return Controller("modal", (Block(sys, tuple(range(len(CHANNELS))), flags),),
                      gains=gains, modal=structure, **options)


__all__ = ["MODES", "MODE_DIRECTION", "modal", "mode_maps"]
