"""Baselines of the paper's comparison: gray-box PEM, black-box ARX/ARMAX/OE/BJ, VRFT. NumPy/SciPy only."""
