"""mps-opt: Model Predictive Simulation with swappable refinement formulations and solvers."""

__version__ = "0.1.0"
