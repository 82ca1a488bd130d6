"""Mode table of the closed loop: eigenvalues, frequency, damping and what each mode is.

Labels come from participation factors (|v_i w_i|, invariant to state scaling) computed in
modal coordinates: the mechanical DOF are already shapes (lateral, heave, roll, pitch, yaw) and
the channel states are rotated into the same shapes plus "warp" (z1 - z2 - z3 + z4), which no
rigid motion makes and no sensor sees. A mode's shape is the shape with the largest
participation, its kind the state group with the largest (mechanical, or one of the channel
states). A mode dominated by a lag state (sensor, derivative filter, amplifier) but more than
three times slower than that lag's own pole 1/T is the rigid-body mode seen through that state
(an ideal-derivative loop makes the filter state carry the velocity), so it is labelled by its
shape alone. For delta = 0 and equal gains per direction the rotation decouples the loop exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..controllers.controller import CHANNEL_STATES, N_CS
from ..model.parameters import Parameters
from .linear_model import LinearModel, structural_zero_count

SHAPES: tuple[str, ...] = ("heave", "roll", "pitch", "warp", "lateral", "yaw")
DOF_SHAPE = {"x": "travel", "y": "lateral", "z": "heave", "alpha": "roll", "beta": "pitch",
             "omega": "yaw"}
KIND_NAMES = {"sensor_v": "sensor lag", "integral": "integrator", "dfilter": "derivative filter",
              "current": "amplifier"}
# rows: channel patterns of each shape (z1, z2, z3, z4, y1, y2), orthonormal
SHAPE_PATTERNS = np.array([
    [0.5, 0.5, 0.5, 0.5, 0, 0],
    [-0.5, -0.5, 0.5, 0.5, 0, 0],
    [0.5, -0.5, 0.5, -0.5, 0, 0],
    [0.5, -0.5, -0.5, 0.5, 0, 0],
    [0, 0, 0, 0, 2**-0.5, 2**-0.5],
    [0, 0, 0, 0, 2**-0.5, -(2**-0.5)],
])


@dataclass(frozen=True)
class Mode:
    """One closed-loop eigenvalue and its identity."""

    eigenvalue: complex  # 1/s
    frequency_hz: float  # |lambda| / 2 pi for oscillatory modes, 0 for real ones
    damping: float  # -Re(lambda)/|lambda|; 1 for a real stable root, -1 real unstable
    shape: str
    kind: str
    structural: bool

    @property
    def label(self) -> str:
        """e.g. 'heave', 'pitch amplifier', 'warp integrator (structural)'."""
        base = self.shape if self.kind == "mechanical" else f"{self.shape} {self.kind}"
        return f"{base} (structural)" if self.structural else base

    def as_dict(self) -> dict[str, object]:
        return {"real": self.eigenvalue.real, "imag": self.eigenvalue.imag,
                "frequency_hz": self.frequency_hz, "damping": self.damping,
                "label": self.label, "shape": self.shape, "kind": self.kind,
                "structural": self.structural}


def modal_transform(model: LinearModel) -> np.ndarray:
    """Orthogonal T: modal coordinates = T @ state (mechanical states unchanged)."""
    nm = 2 * len(model.dofs)
    n = model.a.shape[0]
    t = np.eye(n)
    rot = np.kron(SHAPE_PATTERNS, np.eye(N_CS))  # channel-major states -> shape-major
    t[nm:, nm:] = rot
    return t


def _groups(model: LinearModel) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Shape index and kind index of each modal coordinate."""
    dof_shapes = [DOF_SHAPE[q] for q in model.dofs]
    shape_names = list(dict.fromkeys([*dof_shapes, *SHAPES]))
    kind_names = ["mechanical", *[KIND_NAMES[s] for s in CHANNEL_STATES]]
    shape_of = [shape_names.index(s) for s in dof_shapes] * 2
    kind_of = [0] * (2 * len(model.dofs))
    for shape in SHAPES:
        for k in range(N_CS):
            shape_of.append(shape_names.index(shape))
            kind_of.append(1 + k)
    return np.array(shape_of), np.array(kind_of), shape_names, kind_names


def mode_table(model: LinearModel, p: Parameters) -> list[Mode]:
    """All eigenvalues of the closed loop, sorted by descending real part, labelled.

    The `structural_zero_count(p)` eigenvalues nearest zero are flagged structural (warp
    integrator force fight, or disconnected integrators with K_i = 0): they are exact zeros
    of the model, not instabilities.
    """
    lam, w, v = scipy.linalg.eig(model.a, left=True, right=True)
    t = modal_transform(model)
    vm = t @ v
    wm = t @ w  # T orthogonal: left vectors transform the same way
    part = np.abs(vm * wm.conj())
    part /= part.sum(axis=0, keepdims=True)
    shape_of, kind_of, shape_names, kind_names = _groups(model)
    n_struct = structural_zero_count(p)
    structural = np.zeros(lam.size, dtype=bool)
    if n_struct:
        nearest = np.argsort(np.abs(lam))[:n_struct]
        structural[nearest] = np.abs(lam[nearest]) < 1e-6 * max(1.0, np.abs(lam).max()) ** 0.5
    lag_rates = _lag_rates(p)
    modes = []
    for j in np.argsort(-lam.real, kind="stable"):
        shape_p = np.bincount(shape_of, part[:, j], minlength=len(shape_names))
        kind_p = np.bincount(kind_of, part[:, j], minlength=len(kind_names))
        ev = complex(lam[j])
        mag = abs(ev)
        kind = kind_names[int(np.argmax(kind_p))]
        if kind in lag_rates and mag < lag_rates[kind] / 3.0:
            kind = "mechanical"
        modes.append(Mode(
            eigenvalue=ev,
            frequency_hz=mag / (2 * np.pi) if abs(ev.imag) > 0 else 0.0,
            damping=-ev.real / mag if mag > 0 else 0.0,
            shape=shape_names[int(np.argmax(shape_p))],
            kind=kind,
            structural=bool(structural[j]),
        ))
    return modes


def _lag_rates(p: Parameters) -> dict[str, float]:
    """Open-loop pole magnitude (1/s) of each lag kind; the slowest channel's for T_d."""
    e = p.electronics
    return {"sensor lag": 1.0 / e.sensor_time_constant,
            "amplifier": 1.0 / e.amplifier_time_constant,
            "derivative filter": 1.0 / float(p.control.arrays()["td"].max())}


def spectral_abscissa(a: np.ndarray, n_structural: int) -> float:
    """Largest real part (1/s) of the eigenvalues of `a`, less the structural zeros."""
    lam = np.linalg.eigvals(a)
    if n_structural:
        lam = np.delete(lam, np.argsort(np.abs(lam))[:n_structural])
    return float(lam.real.max())

