"""Controllers as data: the linear laws between the sensors and the amplifiers."""
