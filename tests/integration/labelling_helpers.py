"""What the human-oracle tests share: roles that keep the trial's learner (to read its labelled set afterwards),
and both sides of "the trial trained on exactly the answers given" as comparable rows."""

from __future__ import annotations

from flora.preferences.label_queue import LABEL_VALUE, LabelQueue
from flora.roles import InlineRoles


class KeepLearner(InlineRoles):
    """InlineRoles that remembers every learner it builds (ψ0's pretraining first, the trial's last)."""

    def __init__(self):
        self.learners = []

    def learner(self, spec):
        learner = super().learner(spec)
        self.learners.append(learner)
        return learner


def expected_rows(queue: LabelQueue, given: list[tuple[str, str]]) -> list[tuple]:
    """(first episode, first start, second episode, second start, label value) of every non-skip answer given as
    (pair id, label), sorted."""
    want = []
    for pid, label in given:
        seg = queue.pair(pid).segment
        if label != "skip":
            want.append((seg["first"]["episode"], seg["first"]["start"], seg["second"]["episode"],
                         seg["second"]["start"], LABEL_VALUE[label]))
    return sorted(want)


def labelled_rows(labelled) -> list[tuple]:
    """The same rows of a learner's labelled set, sorted."""
    return sorted((int(labelled.pairs.first.episode[i]), int(labelled.pairs.first.start[i]),
                   int(labelled.pairs.second.episode[i]), int(labelled.pairs.second.start[i]),
                   float(labelled.label[i])) for i in range(len(labelled)))
