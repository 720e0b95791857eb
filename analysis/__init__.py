"""sleepcruise: analysis."""
