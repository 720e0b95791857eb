"""Unit conversions used across the world (SI everywhere else)."""

#: One mile per hour in metres per second (exact: 1609.344 m / 3600 s).
MPH_TO_MPS = 0.44704
