"""The compiled 100 Hz world: field layout and records, road queries, traffic, the ego's autopilot
and motion, the infant's sensors, and the loop.

``from envs import kernel as K`` reads the layout names and the loop from here."""

from envs.kernel.loop import *  # noqa: F403
