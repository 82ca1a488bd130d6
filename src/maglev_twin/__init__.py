"""maglev_twin: MuJoCo digital twin of a 5-DOF magnetically levitated table (Li et al., 2007)."""

from .model.parameters import CHANNELS, ParameterError, Parameters, load_parameters

__all__ = ["CHANNELS", "ParameterError", "Parameters", "load_parameters"]
__version__ = "0.1.0"
