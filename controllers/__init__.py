"""sleepcruise: controllers."""
