"""The driving world of sleepcruise: maps, traffic, ego dynamics, wrist model, gymnasium env."""
