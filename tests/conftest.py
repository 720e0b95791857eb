"""Test set-up: figures draw with the non-interactive Agg backend."""

import matplotlib

matplotlib.use("Agg")

