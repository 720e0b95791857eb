"""Bounds on inputs: sizes that keep memory and run time finite, and physical plausibility.

One place for the limits that the config (:mod:`envs.config`), map files
(:mod:`envs.maps.mapfile`, :mod:`envs.maps.roadmap`), route files (:mod:`envs.maps.route`) and
profile files
(:mod:`envs.vehicle.profiles`) enforce, so a route file cannot bypass a limit the config has. Each
limit
is generous for real use; inputs beyond it are refused at the boundary with a message that says
the limit.

Physical bounds: a posted speed limit of at least 1 m/s (3.6 km/h, below the walking-pace
limits of living streets and the 5 mph of car parks) and at most 70 m/s (252 km/h, above any
public road's);
a path curvature of at most 1/3 m⁻¹ (a 3 m turn radius, tighter than any car's ~5 m minimum
turning circle radius); map coordinates within ±1000 km of the origin.
"""

from __future__ import annotations

#: Posted speed limit, m/s: [1, 70] (3.6–252 km/h ≈ 2.2–156.6 mph). Below 1 m/s a "road" is
#: not driven but crept along (a trip's ETA grows as 1/limit: 1e-300 m/s gives 3e302 s).
SPEED_LIMIT_MIN_MPS = 1.0
SPEED_LIMIT_MAX_MPS = 70.0
#: Smallest radius of any path (m): curvature |κ| ≤ 1 / MIN_TURN_RADIUS_M.
MIN_TURN_RADIUS_M = 3.0
CURVATURE_MAX_1PM = 1.0 / MIN_TURN_RADIUS_M

#: Route length, m (the config's range; route files get the same upper bound).
ROUTE_LENGTH_MIN_M = 200.0
ROUTE_LENGTH_MAX_M = 100_000.0
#: Checkpoint spacing, m (config); a route file's sections are at least SECTION_MIN_M long.
CHECKPOINT_SPACING_MIN_M = 50.0
CHECKPOINT_SPACING_MAX_M = 10_000.0
SECTION_MIN_M = 1.0
#: Sections (checkpoint intervals) in one route.
MAX_SECTIONS = int(ROUTE_LENGTH_MAX_M / CHECKPOINT_SPACING_MIN_M)  # 2000
#: Segments and junctions of one route file; points of its polyline.
MAX_ROUTE_SEGMENTS = 100_000
MAX_ROUTE_JUNCTIONS = 100_000
MAX_POLYLINE_POINTS = 1_000_000

#: Map files: node/edge counts, coordinate magnitude (m), edge chord (m).
MAX_MAP_NODES = 100_000
MAX_MAP_EDGES = 200_000
MAP_COORD_MAX_M = 1_000_000.0
EDGE_CHORD_MIN_M = 1.0
EDGE_CHORD_MAX_M = ROUTE_LENGTH_MAX_M

#: Simulation time: physics tick (s), section timeout (s), ticks per section (the per-section
#: output buffer is ticks × 18 float64 ≈ 144 MB at this many).
DT_MIN_S = 0.001
DT_MAX_S = 0.1
MAX_SECTION_TIME_S = 3600.0
MAX_SECTION_TICKS = 1_000_000

#: Seeds (so they fit the int64 the compiled code and numpy seed sequences use).
SEED_MAX = 2**63 - 1
