"""Mean-square analysis: second-moment operators, spectral radius, thresholds, exact moments."""
