"""The study's storage, and how a trial whose process died is found and run again.

The default storage is the SQLite file ``<out>/study.db``; ``--storage URL`` takes any
database URL Optuna's :class:`optuna.storages.RDBStorage` takes (``sqlite:///…``,
``postgresql://…``, ``mysql+pymysql://…``), so processes on one or many machines share one
study. Every trial records its owner (host name and process id, user attributes ``host`` /
``pid``) and a heartbeat (Optuna's, every :data:`HEARTBEAT_S` seconds). A RUNNING trial is
stale when its owner process on this host is gone (found at once: the resume after a kill),
or when its heartbeat is older than :data:`GRACE_S` (a process on another machine). A stale
trial is marked FAIL and a copy with the same parameters is queued (WAITING), which the next
free process runs under a new trial number: no trial is lost, none is counted twice.
"""

from __future__ import annotations

import contextlib
import copy
import os
import socket
import time
from pathlib import Path
from typing import Any

import optuna
from optuna.storages import RDBStorage, RetryFailedTrialCallback
from optuna.trial import TrialState

#: Heartbeat period and the silence after which a RUNNING trial counts as dead (s).
HEARTBEAT_S = 30
GRACE_S = 120
#: SQLite: how long a writer waits for the file's lock (s) before failing.
SQLITE_TIMEOUT_S = 120
DB_NAME = "study.db"
#: tries to open a new database that other processes are creating at the same moment
CREATE_ATTEMPTS = 10
OWNER_ATTRS = ("host", "pid")


def storage_url(url: str | None, out_dir: str | Path) -> str:
    if url is None:
        return f"sqlite:///{(Path(out_dir) / DB_NAME).resolve()}"
    if "://" not in url:
        raise ValueError(f"--storage {url!r}: expected a database URL such as "
                         "sqlite:///PATH/study.db or postgresql://USER@HOST/DB")
    return url


def _requeue(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
    """Queue a copy of a dead trial (same parameters), without its dead owner."""
    dead = copy.deepcopy(trial)
    for key in OWNER_ATTRS:
        dead.user_attrs.pop(key, None)
    RetryFailedTrialCallback(max_retry=None)(study, dead)


def make_storage(url: str) -> RDBStorage:
    """The RDB storage at ``url`` with heartbeats and the re-queue of stale trials."""
    from sqlalchemy.exc import IntegrityError, OperationalError

    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}}
    for attempt in range(CREATE_ATTEMPTS):
        try:
            return RDBStorage(url, engine_kwargs=kwargs, heartbeat_interval=HEARTBEAT_S,
                              grace_period=GRACE_S, heartbeat_stale_trial_callback=_requeue)
        except (OperationalError, IntegrityError) as err:
            # processes creating one new database together race on its tables: try again
            if attempt + 1 < CREATE_ATTEMPTS:
                time.sleep(0.2 * (attempt + 1))
                continue
            raise ValueError(_cannot(url, err)) from None
        except Exception as err:  # sqlalchemy's errors: a bad URL, a missing driver
            raise ValueError(_cannot(url, err)) from None
    raise AssertionError("unreachable")


def _cannot(url: str, err: Exception) -> str:
    first = str(err).splitlines()[0] if str(err) else ""
    return f"--storage {url!r}: cannot open it ({type(err).__name__}: {first})"


def owner() -> dict[str, Any]:
    return {"host": socket.gethostname(), "pid": os.getpid()}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def recover_dead_trials(study: optuna.Study) -> list[int]:
    """Fail and re-queue every RUNNING trial whose owner on this host is gone, then every one
    whose heartbeat went silent (other hosts); the numbers of the trials failed here."""
    host = socket.gethostname()
    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if t.user_attrs.get("host") != host or "pid" not in t.user_attrs:
            continue
        pid = int(t.user_attrs["pid"])
        if pid == os.getpid() or _alive(pid):
            continue
        with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
            if study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL):
                failed.append(t.number)
                _requeue(study, study._storage.get_trial(t._trial_id))
    optuna.storages.fail_stale_trials(study)
    return failed
