"""Clients of the NeuroStudio engine: example worlds, action spaces and baselines."""
