"""Driving a section: the backend interface, the scenario a trip draws, the numba backend and the
SUMO backend."""
