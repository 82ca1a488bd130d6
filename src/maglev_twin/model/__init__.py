"""Physics of the machine: parameters, geometry, force law, motor (pure numpy)."""
