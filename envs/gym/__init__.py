"""The gymnasium face of the world: the env, its observation features, the paper's reward, trip
records and rendering."""
