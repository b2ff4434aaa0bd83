"""The states of a study cell and the moves between them: the runner's state machine.

A cell's ``state.json`` stores its state as ``status``; the strings are :class:`CellState`'s values
(``"pending"``, ``"collect"``, ``"queued"``, ``"train"``, ``"eval"``, ``"collect done"``, ``"train
done"``, ``"done"``, ``"failed"``), and ``stereopatch study status`` prints them (plus ``"damaged"``
for a cell whose files it cannot read). They are the on-disk contract: a member is never renamed.

Within one run of ``stereopatch study run`` each unfinished cell starts :attr:`~CellState.PENDING`
(whatever an earlier run left in its ``state.json``: a new run picks a cell up from its stages'
marker files, not from its status) and moves only as :data:`TRANSITIONS` allows; the runner's
scheduler (``runner.Scheduler``) makes every move through :func:`transition`, which raises
:class:`IllegalTransition` naming both states on any other. The moves::

    pending    -> collect | queued | eval | failed | <finished>    (the first unfinished stage)
    collect    -> collect | queued | eval | failed | <finished>    (retry, the next stage, given up)
    queued     -> train                                            (a training slot came free)
    train      -> train | eval | failed | train done | done        (retry, evaluation, given up)
    eval       -> eval | failed | done                             (retry, finished, given up)
    <finished> = collect done | train done | done                  (``--stop-after`` collect | train | eval)

``pending -> failed`` is a cell waiting for demonstrations another cell of the same data key
collects, when that collection fails; ``pending`` / ``collect`` straight to a later stage or
finished is a cell whose later stages are already on disk (a policy trained by an earlier run).
Finished, failed and damaged cells make no further move in this run (``--resume`` starts a new one).
"""

from __future__ import annotations

import enum


class CellState(str, enum.Enum):
    """A study cell's state; the value is the ``status`` string of ``state.json``."""

    PENDING = "pending"  # nothing started in this run (or ever)
    COLLECTING = "collect"  # its demonstrations are being collected
    QUEUED = "queued"  # waiting for a training slot
    TRAINING = "train"  # its policy is being trained
    EVALUATING = "eval"  # its policy is being evaluated
    COLLECTED = "collect done"  # finished: the run stopped after collection (--stop-after collect)
    TRAINED = "train done"  # finished: the run stopped after training (--stop-after train)
    DONE = "done"  # finished: evaluated (eval.json written)
    FAILED = "failed"  # a stage failed on every attempt (state.json: failed_stage, errors)
    DAMAGED = "damaged"  # only ``study status`` says so: the cell's files cannot be read

    def __str__(self) -> str:  # the on-disk spelling, also in f-strings
        return self.value

    @classmethod
    def parse(cls, status: object) -> CellState:
        """The state a ``state.json`` ``status`` names; ValueError naming it and the known ones."""
        try:
            return cls(status)
        except ValueError:
            raise ValueError(f"unknown cell status {status!r} (known: "
                             f"{', '.join(repr(s.value) for s in cls)})") from None

    @classmethod
    def running(cls, stage: str) -> CellState:
        """The state of a cell whose ``stage`` (collect | train | eval) was submitted."""
        return _RUNNING[stage]

    @classmethod
    def finished(cls, stop_after: str) -> CellState:
        """The state of a cell whose last requested stage (``--stop-after``) is finished."""
        return _FINISHED[stop_after]

    @property
    def terminal(self) -> bool:
        """No move leaves this state within a run."""
        return not TRANSITIONS[self]


S = CellState
FINISHED_STATES = frozenset({S.COLLECTED, S.TRAINED, S.DONE})

TRANSITIONS: dict[CellState, frozenset[CellState]] = {
    S.PENDING: frozenset({S.COLLECTING, S.QUEUED, S.EVALUATING, S.FAILED, *FINISHED_STATES}),
    S.COLLECTING: frozenset({S.COLLECTING, S.QUEUED, S.EVALUATING, S.FAILED, *FINISHED_STATES}),
    S.QUEUED: frozenset({S.TRAINING}),
    S.TRAINING: frozenset({S.TRAINING, S.EVALUATING, S.FAILED, S.TRAINED, S.DONE}),
    S.EVALUATING: frozenset({S.EVALUATING, S.FAILED, S.DONE}),
    S.COLLECTED: frozenset(),
    S.TRAINED: frozenset(),
    S.DONE: frozenset(),
    S.FAILED: frozenset(),
    S.DAMAGED: frozenset(),
}

_RUNNING = {"collect": S.COLLECTING, "train": S.TRAINING, "eval": S.EVALUATING}
_FINISHED = {"collect": S.COLLECTED, "train": S.TRAINED, "eval": S.DONE}


class IllegalTransition(RuntimeError):
    """A move :data:`TRANSITIONS` does not allow (a bug in the scheduler, never bad input)."""


def transition(old: CellState, new: CellState, what: str = "cell") -> CellState:
    """``new`` when ``old -> new`` is allowed; :class:`IllegalTransition` naming both otherwise."""
    if new not in TRANSITIONS[old]:
        allowed = ", ".join(sorted(repr(s.value) for s in TRANSITIONS[old])) or "none"
        raise IllegalTransition(f"{what}: no move from {old.value!r} to {new.value!r} "
                                f"(allowed from {old.value!r}: {allowed})")
    return new
