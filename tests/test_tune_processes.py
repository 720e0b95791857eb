"""The tuner across processes, on the synthetic family (tests/tuning_support.py run as a
script): a study killed mid-trial and resumed by the same command finishes exactly its trials
with none lost or repeated; two processes on one SQLite storage finish N trials between them,
no duplicates."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
from optuna.trial import TrialState

SUPPORT = Path(__file__).with_name("tuning_support.py")
ROOT = Path(__file__).resolve().parents[1]
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)


def _start(out: Path, trials: int, sleep_s: float, storage: str | None = None,
           go: Path | None = None):
    args = [sys.executable, str(SUPPORT), str(out), str(trials), str(sleep_s)]
    if storage:
        args.append(storage)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if go is not None:
        env["TUNE_GO_FILE"] = str(go)
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env)


def _load(url: str) -> optuna.Study:
    return optuna.load_study(study_name="synthetic", storage=url)


def _wait_for(pred, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return
        time.sleep(0.2)
    raise AssertionError("timed out")


def _check_exact(study: optuna.Study, n: int) -> list:
    trials = study.get_trials()
    numbers = [t.number for t in trials]
    assert len(numbers) == len(set(numbers)), "duplicate trial numbers"
    done = [t for t in trials if t.state in FINISHED]
    assert len(done) == n, [(t.number, t.state.name) for t in trials]
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    return done


def test_killed_mid_trial_then_resumed_finishes_exactly_n(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'study.db'}"
    n = 5
    proc = _start(tmp_path, n, 0.4)

    def running_after_two() -> bool:
        if not (tmp_path / "study.db").exists():
            return False
        try:
            trials = _load(url).get_trials()
        except Exception:  # the study is not created yet
            return False
        done = [t for t in trials if t.state in FINISHED]
        # mid-trial: its owner recorded and its parameters drawn (the objective records the
        # owner first, so a kill between the two would leave a trial with no params to retry)
        return len(done) >= 2 and any(t.state == TrialState.RUNNING and "pid" in t.user_attrs
                                      and t.params for t in trials)

    _wait_for(running_after_two)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    killed = [t for t in _load(url).get_trials() if t.state == TrialState.RUNNING]
    assert len(killed) == 1
    killed_trial = killed[0]

    again = _start(tmp_path, n, 0.4)  # the same command
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err.decode()[-2000:]
    study = _load(url)
    done = _check_exact(study, n)
    failed = [t for t in study.get_trials() if t.state == TrialState.FAIL]
    assert [t.number for t in failed] == [killed_trial.number]
    retry = [t for t in done if t.system_attrs.get("failed_trial") == killed_trial.number]
    assert len(retry) == 1 and retry[0].params == killed_trial.params
    assert retry[0].number > killed_trial.number
    table = (tmp_path / "study.csv").read_text().splitlines()
    assert len(table) == 1 + n + 1  # header, n finished, the failed one


def test_two_processes_share_one_sqlite_study(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    n = 10
    go = tmp_path / "go"
    procs = [_start(tmp_path / f"p{i}", n, 0.3, url, go) for i in range(2)]
    _wait_for(lambda: len(list(tmp_path.glob("go.*.ready"))) == 2)  # both imported
    go.write_text("")
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()[-2000:]
    study = _load(url)
    done = _check_exact(study, n)
    pids = {t.user_attrs["pid"] for t in done}
    assert len(pids) == 2, "both processes ran trials"
    assert {p.pid for p in procs} == pids
    surplus = [t for t in study.get_trials() if t.user_attrs.get("surplus")]
    assert all(t.state == TrialState.FAIL and not t.params for t in surplus)
