"""maglev_twin: MuJoCo digital twin of a 5-DOF magnetically levitated table (Li et al., 2007).

Entry points: ``Parameters`` (the parameter set), ``load_scenario`` (a scenario TOML),
``run_scenario`` (one twin run), ``run_batch`` and ``run_summaries`` (many runs on threads).
Everything but the errors is imported on first use (PEP 562), so ``import maglev_twin`` loads
neither numpy nor MuJoCo nor numba (the command line catches a Ctrl-C from its first line on).
"""

from importlib import import_module
from typing import Any

from .errors import ParameterError

_LAZY = {
    "CHANNELS": ".model.parameters",
    "Parameters": ".model.parameters",
    "load_parameters": ".model.parameters",
    "load_scenario": ".io.scenario",
    "run_scenario": ".sim.twin",
    "run_batch": ".sim.batch",
    "run_summaries": ".sim.batch",
}
"""Top-level name -> the module it is imported from on first access."""

__all__ = ["ParameterError", *_LAZY]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
