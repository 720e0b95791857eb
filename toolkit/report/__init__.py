"""Results a reader can check without rerunning: compact bundles of a run's per-trip table
and manifest (:mod:`toolkit.report.bundle`), every results table of a bundle
(:mod:`toolkit.report.tables`), and the report — Markdown, figures, one self-contained HTML
page and the README's results blocks (:mod:`toolkit.report.document`)."""
