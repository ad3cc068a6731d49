"""Which FAIL trials run again, and whether a grid is covered: the controller's retry rules.

Every FAIL trial the controller tells carries ``flora.fail`` (set just before the tell: Optuna refuses user
attrs on a finished trial), saying why:

* ``interrupted``: its controller stopped (Ctrl-C, SIGTERM, SIGKILL, a lost host) or gave it back
  (withdrawn). The trial did nothing wrong, so it is retried with the same params however often this
  happens, and spends no retry; ``flora.interrupts`` counts the interruptions along its chain.
* ``failed``: the trial's own code failed. Retried while ``retry_count < max_retries``.
* ``final``: never retried: the same params would fail again (an invalid config, a non-finite objective),
  or a withdrawn trial whose slot another controller's trial already fills.

A retry is an enqueued trial with user attrs ``retry_of`` (the failed trial's number), ``retry_count`` (real
failures so far along the chain) and ``flora.interrupts``. :func:`requeue` gives every FAIL trial that is
owed a retry and has none its retry: it finds existing retries by ``retry_of``, so it can run any number
of times, and a controller killed between its tell and its enqueue only moves the enqueue to the next
requeue (any controller's). Callers hold the study's claim lock (orchestration.locks): Optuna's own
``enqueue_trial(skip_if_exists=True)`` "might produce duplicated trials if called simultaneously by
multiple processes" (its docstring), and one grid point enqueued twice would run twice.

For grid and bruteforce sweeps, GridSampler and BruteForceSampler count every finished trial, FAIL
included, as a visited point, and once all points are visited they pick one at random again (GridSampler
warns "re-evaluating a configuration because the grid has been exhausted"). So the controller asks the
sampler only while some point has no trial at all (:func:`can_ask`); a point whose retries are used up is
reported (:func:`given_up`), never silently replaced by a second run of another point.
"""

from __future__ import annotations

from typing import Any, Callable
from orchestration import store_layout as layout

FAIL_KIND, INTERRUPTS = layout.FAIL_KIND, layout.INTERRUPTS
INTERRUPTED, FAILED, FINAL = "interrupted", "failed", "final"
LOST = "lost: its controller stopped"


def safe_tell(study, trial, values=None, state=None) -> bool:
    """``study.tell`` that returns False when the trial was already finished (another controller won).

    GridSampler/BruteForceSampler call ``study.stop()`` in ``after_trial`` once the grid is used up,
    which raises outside ``optimize``; the state is stored before that (optuna/study/_tell.py), so it
    is ignored here.
    """
    import optuna

    try:
        study.tell(trial, values, state=state)
    except RuntimeError as exc:
        if isinstance(exc, optuna.exceptions.UpdateFinishedTrialError):
            return False
        if "Study.stop" not in str(exc):
            raise
    except ValueError as exc:
        if "Cannot tell a" in str(exc):
            return False
        raise
    return True


def fail(study, trial, kind: str, error: str) -> bool:
    """Tell ``trial`` (a Trial or a FrozenTrial) FAIL, recording why; False if it was already finished."""
    from optuna.trial import TrialState

    for key, value in ((FAIL_KIND, kind), (layout.ERROR, error[:2000])):
        try:  # through the storage: a FrozenTrial has no setter, and a Trial's would also work
            study._storage.set_trial_user_attr(trial._trial_id, key, value)
        except Exception:  # noqa: BLE001 - finished meanwhile; safe_tell below decides
            pass
    return safe_tell(study, trial.number, state=TrialState.FAIL)


def _owed(t, max_retries: int) -> dict | None:
    """The user attrs of the retry FAIL trial ``t`` is owed, or None."""
    kind = t.user_attrs.get(FAIL_KIND)
    count, interrupts = int(t.user_attrs.get("retry_count", 0)), int(t.user_attrs.get(INTERRUPTS, 0))
    if kind == INTERRUPTED:
        return {"retry_of": t.number, "retry_count": count, INTERRUPTS: interrupts + 1}
    if kind == FAILED and count < max_retries:
        return {"retry_of": t.number, "retry_count": count + 1, INTERRUPTS: interrupts}
    return None  # FINAL, used up, or a FAIL from before these rules (never retried after the fact)


def requeue(study, max_retries: int, trials: list | None = None) -> list[int]:
    """Enqueue the retry of every FAIL trial that is owed one and has none; returns the retried numbers."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False) if trials is None else trials
    retried = {t.user_attrs.get("retry_of") for t in trials}
    out = []
    for t in trials:
        if t.state != TrialState.FAIL or t.number in retried:
            continue
        attrs = _owed(t, max_retries)
        if attrs is not None:
            study.enqueue_trial(dict(t.params), user_attrs=attrs)
            out.append(t.number)
    return out


def recover_stale(study, owner, stale_s: float, max_retries: int, on_failed: Callable[[Any], None] | None = None,
                  claimed: bool = False) -> list[int]:
    """Fail every stale RUNNING trial as interrupted, then :func:`requeue`; returns the failed numbers.

    ``claimed``: the caller holds the claim lock, under which every controller stamps its owner on a trial
    right after asking for it, so a RUNNING trial without an owner is one whose controller died in between:
    it is reclaimed at once instead of after ``stale_s`` by its start time. ``on_failed(frozen_trial)`` runs
    for the trials this call failed (the MLflow side).
    """
    from optuna.trial import TrialState

    from sweeps.resume import OWNER, is_stale

    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        orphan = claimed and not t.user_attrs.get(OWNER)
        if not (orphan or is_stale(t, owner, stale_s)):
            continue
        if not fail(study, t, INTERRUPTED, LOST):
            continue
        failed.append(t.number)
        if on_failed is not None:
            on_failed(t)
    requeue(study, max_retries)
    return failed


# ----------------------------------------------------------------------------------------------------------------
# Grid coverage

# Grid classes per spec hash: counting them builds one trial config per new prefix of every grid point, and
# can_ask runs before every ask.
_CLASSES: dict[str, dict[tuple, int]] = {}


def _grid(sweep) -> dict[tuple, int] | None:
    """The grid's points as :func:`sweeps.conditional.grid_classes`: params key -> number of points, or None."""
    from sweeps.conditional import grid_classes, plan
    from sweeps.space import grid

    g = grid(list(sweep.dims)) if sweep.method in ("grid", "bruteforce") else None
    if not g:
        return None
    if sweep.sha not in _CLASSES:
        _CLASSES[sweep.sha] = grid_classes(plan(sweep.base, list(sweep.dims), sweep.cases), g)
    return _CLASSES[sweep.sha]


def _point(t) -> tuple:
    from sweeps.conditional import params_key

    params = t.params or t.system_attrs.get("fixed_params", {})  # a WAITING trial has only its fixed params
    return params_key(params)


def can_ask(sweep, trials: list) -> bool:
    """Whether ``study.ask`` would start a trial that is not a second run of a point already tried: a
    WAITING trial is there (ask takes it first), or some grid point has no trial at all.

    A trial holds only the params it reads, so the points that differ only in what it ignores (a full
    fine-tune's ``adapter.rank``) share its params: a class of n points is covered by n trials of those
    params. Only first tries count (no ``retry_of``): a retry reruns its original's point, the sampler
    handed each first try a point of its own."""
    from optuna.trial import TrialState

    if any(t.state == TrialState.WAITING for t in trials):
        return True
    classes = _grid(sweep)
    if classes is None:
        return True
    tried: dict[tuple, int] = {}
    for t in trials:
        if "retry_of" not in t.user_attrs:
            tried[_point(t)] = tried.get(_point(t), 0) + 1
    return any(tried.get(k, 0) < n for k, n in classes.items())


def given_up(sweep, trials: list) -> list[dict]:
    """Grid points tried, never COMPLETE or PRUNED, and with nothing in flight or waiting: after a
    :func:`requeue`, points whose retries are used up (each with its FAIL counts); [] for other samplers.
    Each is named by the params its trials hold (see :func:`can_ask`)."""
    from optuna.trial import TrialState

    if _grid(sweep) is None:
        return []
    by_point: dict[tuple, list] = {}
    for t in trials:
        by_point.setdefault(_point(t), []).append(t)
    out = []
    for p, ts in sorted(by_point.items(), key=lambda kv: repr(kv[0])):
        if all(t.state == TrialState.FAIL for t in ts):
            real = sum(t.user_attrs.get(FAIL_KIND) in (FAILED, FINAL) for t in ts)
            out.append({"params": dict(p), "failed": real, "interrupted": len(ts) - real})
    return out


def fail_counts(trials: list) -> tuple[int, int]:
    """(FAIL trials that failed themselves, FAIL trials that were interrupted or withdrawn)."""
    from optuna.trial import TrialState

    fails = [t for t in trials if t.state == TrialState.FAIL]
    interrupted = sum(t.user_attrs.get(FAIL_KIND) == INTERRUPTED or bool(t.user_attrs.get(layout.WITHDRAWN))
                      for t in fails)
    return len(fails) - interrupted, interrupted
