"""Scripts that reproduce the paper's figures (one per figure, plus run_all)."""
