"""Studies built on the library: the case study, sweeps, recorded pedestrians, figures, CLI."""
