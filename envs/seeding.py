"""Independent random streams for trips and controllers
(docs/evaluation.md#crossed-trips-and-paired-comparisons).

A trip is (traffic setting, trip seed). Its route is drawn from both, so settings × seeds
trips have settings × seeds routes; a random controller draws from a stream keyed by
(setting, seed, controller spec), so it neither repeats across settings nor shares its draws
with another controller. Keys are mixed by :class:`numpy.random.SeedSequence`; strings are
hashed with SHA-256 (stable across processes and Python versions, unlike ``hash``).
"""

from __future__ import annotations

import hashlib

import numpy as np

#: Word that separates controller streams from the simulation's own streams.
CONTROLLER_STREAM_KEY = 0xC7A1


def setting_word(setting: int | None) -> int:
    """A traffic setting as a non-negative seed word: None → 0, setting k → k + 1."""
    if setting is None:
        return 0
    if int(setting) < 0:
        raise ValueError(f"setting = {setting!r}: must be None or an int >= 0")
    return int(setting) + 1


def stable_hash(text: str) -> int:
    """A 64-bit non-negative integer of ``text`` (SHA-256 prefix; the same in every process)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")


def controller_seed(setting: int | None, trip_seed: int, spec: str) -> int:
    """The seed (a 63-bit int) of a controller's randomness on trip (setting, trip_seed).

    ``spec`` is the controller's spec string without its label (``"rand"``,
    ``"rand:discrete=false"``): the same controller gets the same draws on the same trip,
    and different settings, seeds or specs get independent streams.
    """
    if int(trip_seed) < 0:
        raise ValueError(f"trip_seed = {trip_seed!r}: must be an int >= 0")
    ss = np.random.SeedSequence(
        [setting_word(setting), int(trip_seed), stable_hash(spec.strip()), CONTROLLER_STREAM_KEY]
    )
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))
