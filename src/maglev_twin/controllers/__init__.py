"""Controllers as data: the linear laws between the sensors and the amplifiers."""

from .controller import MAX_STATES, Block, Controller, from_lti, pid, pid_from_parameters
from .modal import MODES, modal

__all__ = ["MAX_STATES", "MODES", "Block", "Controller", "from_lti", "modal", "pid",
           "pid_from_parameters"]
