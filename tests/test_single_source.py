"""The comfort class (paper Fig. 4) and the late rate are defined once, in analysis.metrics,
and the runner, the summaries, the claims and the figures all agree with it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis import figures, metrics
from analysis.stats import controller_summary

ROOT = Path(__file__).resolve().parents[1]
ENV = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}


def test_class_column_uses_comfort_class_and_keeps_a_given_column() -> None:
    df = pd.DataFrame({"rel_max_movement": [0.3, 0.9, 0.5, 0.4],
                       "late_rate": [0.2, 0.2, 1.5, 0.5]}, index=[3, 5, 7, 9])
    cls = metrics.class_column(df)
    assert list(cls) == ["good", "poor", "acceptable", "acceptable"]
    assert list(cls.index) == [3, 5, 7, 9]
    assert list(metrics.comfort_classes(df.rel_max_movement, df.late_rate)) == list(cls)
    given = df.assign(**{"class": ["poor"] * 4})
    assert list(metrics.class_column(given)) == ["poor"] * 4
    with pytest.raises(ValueError, match="late_rate"):
        metrics.class_column(df[["rel_max_movement"]])


def test_runner_summary_and_figures_agree_on_classes_and_late_rate(tmp_path) -> None:
    from toolkit import runner

    df = runner.run_comparison(["actn:2", "actn:8"], [0], [0, 1], tmp_path, env_config=ENV,
                               workers=1, progress=False)
    # runner's class column == the single definition
    assert list(df["class"]) == metrics.comfort_classes(df.rel_max_movement, df.late_rate)
    # the late rate of each trip == metrics.late_rate of its final ETA/ATA
    for _, r in df.iterrows():
        assert r.late_rate == pytest.approx(metrics.late_rate(r.final_eta_s, r.final_ata_s))
    # summary class counts == the runner's classes
    s = controller_summary(df, n_boot=50).set_index("controller")
    for name, g in df.groupby("controller"):
        counts = g["class"].value_counts()
        for c in ("good", "acceptable", "poor"):
            assert s.loc[name, f"n_{c}"] == counts.get(c, 0)
    # figures size bubbles by the same classes, with or without the class column
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2)
    try:
        figures.draw_cloud(a1, df)
        figures.draw_cloud(a2, df.drop(columns="class"))
        s1 = np.concatenate([c.get_sizes() for c in a1.collections])
        s2 = np.concatenate([c.get_sizes() for c in a2.collections])
        np.testing.assert_array_equal(s1, s2)
    finally:
        plt.close(fig)


def test_no_second_definition_of_class_or_thresholds() -> None:
    """Only analysis/metrics.py classifies or spells the class thresholds."""
    offenders = []
    pat = re.compile(r"comfort_class\(|\b0\.[48]\b.*(movement|late)|(movement|late).*\b0\.[48]\b")
    for pkg in ("analysis", "toolkit", "paper_repro"):
        for path in (ROOT / pkg).rglob("*.py"):
            if path == ROOT / "analysis" / "metrics.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if pat.search(code) and '"""' not in code and "(movement 0.4" not in code:
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
