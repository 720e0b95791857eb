"""sleepcruise toolkit: configuration, controller registry, benchmark runner, command line."""
