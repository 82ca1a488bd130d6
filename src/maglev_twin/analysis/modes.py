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

A digital controller's loop is discrete-time (:mod:`.linear_model`): its eigenvalues z are
reported as their continuous equivalents s = log(z)/T (frequency and damping of s), with z
kept; the computation delay's z = 0 has no continuous equivalent and is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..controllers.modal import MODES
from ..model.parameters import CHANNELS, Parameters
from .linear_model import (
    LinearModel,
    continuous_equivalent,
    loop_eigenvalues,
    structural_zero_count,
)

SHAPES: tuple[str, ...] = ("heave", "roll", "pitch", "warp", "lateral", "yaw")
DOF_SHAPE = {"x": "travel", "y": "lateral", "z": "heave", "alpha": "roll", "beta": "pitch",
             "omega": "yaw"}
KINDS: tuple[str, ...] = ("mechanical", "sensor lag", "integrator", "derivative filter",
                         "controller", "amplifier", "delay")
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
    z: complex | None = None  # the discrete eigenvalue e^{lambda T} (digital loop), else None

    @property
    def label(self) -> str:
        """e.g. 'heave', 'pitch amplifier', 'warp integrator (structural)'."""
        base = self.shape if self.kind == "mechanical" else f"{self.shape} {self.kind}"
        return f"{base} (structural)" if self.structural else base

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "real": self.eigenvalue.real, "imag": self.eigenvalue.imag,
            "frequency_hz": self.frequency_hz, "damping": self.damping, "label": self.label,
            "shape": self.shape, "kind": self.kind, "structural": self.structural}
        if self.z is not None:
            out.update({"z_real": self.z.real, "z_imag": self.z.imag, "z_abs": abs(self.z)})
        return out


def modal_transform(model: LinearModel) -> tuple[np.ndarray, list[str | None], list[str]]:
    """Orthogonal T (modal coordinates = T @ state), and the shape and kind of each coordinate.

    Mechanical states keep their DOF's shape. Each kind of per-channel state (sensor lag,
    amplifier, a decentralised controller's integrator or filter) present on all six channels
    is rotated by SHAPE_PATTERNS into heave, roll, pitch, warp, lateral, yaw; a modal
    controller's states already belong to a mode; other controller states have no shape.
    """
    n = model.a.shape[0]
    t = np.zeros((n, n))
    shapes: list[str | None] = [None] * n
    kinds = list(model.state_kinds)
    row = 0
    done = np.zeros(n, bool)
    for j, kind in enumerate(model.state_kinds):
        if kind == "mechanical":
            t[row, j] = 1.0
            shapes[row] = DOF_SHAPE.get(model.states[j])
            kinds[row] = kind
            done[j] = True
            row += 1
    groups: dict[tuple[str, str], list[int]] = {}
    for j, (kind, key) in enumerate(zip(model.state_kinds, model.state_keys, strict=True)):
        if not done[j] and key in CHANNELS:
            suffix = model.states[j].partition(".")[2]
            groups.setdefault((kind, suffix), []).append(j)
    for (kind, _), idx in groups.items():
        chans = [CHANNELS.index(model.state_keys[j]) for j in idx]
        if sorted(chans) != list(range(len(CHANNELS))):
            continue
        order = np.array(idx)[np.argsort(chans)]
        for s, pattern in enumerate(SHAPE_PATTERNS):
            t[row, order] = pattern
            shapes[row] = SHAPES[s]
            kinds[row] = kind
            row += 1
        done[order] = True
    for j in np.flatnonzero(~done):
        t[row, j] = 1.0
        key = model.state_keys[j]
        shapes[row] = key if key in MODES else None
        kinds[row] = model.state_kinds[j]
        row += 1
    return t, shapes, kinds


def mode_table(model: LinearModel, p: Parameters) -> list[Mode]:
    """All eigenvalues of the closed loop, sorted by descending real part, labelled.

    The `structural_zero_count(model)` eigenvalues nearest zero are flagged structural (the
    integrators' warp force fight of a decentralised PID): exact zeros of the model, not
    instabilities.
    """
    lam, w, v = loop_eigenvalues(model)
    t, shapes, kinds = modal_transform(model)
    vm = t @ v
    wm = t @ w  # T orthogonal: left vectors transform the same way
    part = np.abs(vm * wm.conj())
    part /= part.sum(axis=0, keepdims=True)
    shape_names = list(dict.fromkeys([s for s in shapes if s is not None]))
    shape_of = np.array([shape_names.index(s) if s is not None else -1 for s in shapes])
    kind_of = np.array([KINDS.index(k) for k in kinds])
    n_struct = structural_zero_count(model)
    structural = np.zeros(lam.size, dtype=bool)
    if n_struct:
        nearest = np.argsort(np.abs(lam))[:n_struct]
        structural[nearest] = True
    lag_rates = _lag_rates(p, model)
    has_shape = shape_of >= 0
    modes = []
    for j in np.argsort(-lam.real, kind="stable"):
        shape_p = np.bincount(shape_of[has_shape], part[has_shape, j],
                              minlength=len(shape_names))
        kind_p = np.bincount(kind_of, part[:, j], minlength=len(KINDS))
        ev = complex(lam[j])
        mag = abs(ev)
        kind = KINDS[int(np.argmax(kind_p))]
        if kind in lag_rates and mag < lag_rates[kind] / 3.0:
            kind = "mechanical"
        modes.append(Mode(
            eigenvalue=ev,
            frequency_hz=mag / (2 * np.pi) if abs(ev.imag) > 0 else 0.0,
            damping=-ev.real / mag if mag > 0 else 0.0,
            shape=shape_names[int(np.argmax(shape_p))] if shape_names else "controller",
            kind=kind,
            structural=bool(structural[j]),
            z=complex(np.exp(ev * model.dt)) if model.discrete else None,
        ))
    return modes


def _lag_rates(p: Parameters, model: LinearModel) -> dict[str, float]:
    """Open-loop pole magnitude (1/s) of each lag kind; the slowest derivative filter's."""
    e = p.electronics
    rates = {"sensor lag": 1.0 / e.sensor_time_constant,
             "amplifier": 1.0 / e.amplifier_time_constant}
    filters = [g.td for g in model.controller.gains.values()]
    if filters:
        rates["derivative filter"] = 1.0 / max(filters)
    return rates


def spectral_abscissa(a: np.ndarray, n_structural: int, dt: float = 0.0) -> float:
    """Largest real part (1/s) of the eigenvalues of `a`, less the structural zeros; for a
    discrete loop (sample time dt > 0) of their continuous equivalents, log(max |z|)/dt, so
    that < 0 is |z| < 1 either way."""
    lam = np.linalg.eigvals(a)
    if dt > 0:
        lam, _ = continuous_equivalent(lam, dt)
    if n_structural:
        lam = np.delete(lam, np.argsort(np.abs(lam))[:n_structural])
    return float(lam.real.max())

