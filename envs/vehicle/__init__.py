"""The ego vehicle: aggressiveness profiles, the low-level (autopilot) seat, and road roughness for
the quarter car."""
