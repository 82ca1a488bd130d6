"""Linear analysis: closed loop, modes, stability maps, margins, the paper's form."""
