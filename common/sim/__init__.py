"""Simulated plants in MuJoCo and the chapter-3 simulations."""
