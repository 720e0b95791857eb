"""Road maps and routes: the road-map and lane-map models, the generators and CARLA's Town07, route
planning, OpenDRIVE import, map files and the free-flow ETA."""
