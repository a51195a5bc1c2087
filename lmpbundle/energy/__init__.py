"""Energy: the model's parameters (gamma and B, the angle coefficient rule) and the numpy
reference energy and gradient. Imports geometry and the foundation only."""
