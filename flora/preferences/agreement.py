"""How far people's labels can be trusted: agreement with the target reward, between annotators, and latency.

Three measurements, all from the answers in the label queue (:meth:`flora.preferences.label_queue.LabelQueue.
annotations`) plus what the trial itself knows:

* **gold agreement**: gold pairs are held-out pairs that the target reward (``original + style_weight * style``,
  the scripted teacher's, undiscounted) orders by a wide margin, mixed into the rounds unannounced. The share of an
  annotator's gold answers that name the segment the target prefers ("equal" counts as a disagreement: the margin
  is wide by construction; "skip" is left out): the gold-standard questions of crowd-sourced labelling, which tell
  an annotator who reads the clips from one who clicks at random (about 0.5).
* **target agreement** (:func:`target_label` on every ordinary pair a person answered): the same share on the pairs
  the trial trained on, without the wide margin, so it also shows how hard the asked pairs were.
* **inter-annotator agreement**, on the gold pairs, which every annotator of a study is shown once: the raw share
  of agreeing (item, annotator pair) comparisons, and Light's kappa (the mean of Cohen's kappa over annotator pairs;
  Light 1971; Hallgren 2012, "Computing inter-rater reliability for observational data", Tutor. Quant. Methods
  Psychol. 8(1)), which corrects each pair's agreement for what its marginals give by chance.
  Both need two annotators with common gold answers; the keys are absent otherwise, never 0 or NaN.

Latency is the seconds between the page showing a pair and its answer (:meth:`LabelQueue.answer`).

Metric keys (``human/...``; per annotator ``human/annotator/<name>/...``, the name reduced to MLflow's metric-name
characters) are flat floats, so they go to MLflow with the trial's other metrics.
"""

from __future__ import annotations

import itertools
import re
from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np

from flora.preferences.label_queue import Annotation
from flora.preferences.oracle import step_targets
from flora.types import PairBatch

CATEGORIES = ("left", "right", "equal")


def target_returns(pairs: PairBatch, style_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """(B,) undiscounted target returns of both halves, float64: the scripted teacher's per-step target
    (:func:`flora.preferences.oracle.step_targets`) summed over the segment."""
    r1, r2 = step_targets(pairs, style_weight)
    return r1.sum(axis=1), r2.sum(axis=1)


def target_label(pairs: PairBatch, style_weight: float) -> list[str]:
    """What the target reward says of each pair: 'right' when the second segment's return is higher, 'left' when
    the first's is, 'equal' when they tie (the page's labels, flora.preferences.label_queue.LABELS)."""
    r1, r2 = target_returns(pairs, style_weight)
    return ["right" if b > a else "left" if a > b else "equal" for a, b in zip(r1, r2)]


def widest_margin(candidates: PairBatch, n: int, style_weight: float) -> PairBatch:
    """The ``n`` pairs of ``candidates`` whose target returns differ most: gold pairs, which anyone who watches
    the clips with the target in mind should order as the target does."""
    r1, r2 = target_returns(candidates, style_weight)
    order = np.argsort(-np.abs(r2 - r1), kind="stable")
    return candidates.take(order[:n])


def metric_name(annotator: str) -> str:
    """``annotator`` in the characters MLflow allows in a metric key (letters, digits, ``_-. /``), without ``/``."""
    return re.sub(r"[^A-Za-z0-9_.\- ]", "_", annotator).strip() or "_"


def cohen_kappa(a: Sequence[str], b: Sequence[str]) -> float | None:
    """Cohen's kappa of two annotators' labels of the same items; None when chance agreement is 1 (both always
    gave one and the same label: kappa is undefined there)."""
    n = len(a)
    if n == 0 or n != len(b):
        return None
    observed = sum(x == y for x, y in zip(a, b)) / n
    chance = sum((list(a).count(c) / n) * (list(b).count(c) / n) for c in CATEGORIES)
    if chance >= 1.0:
        return None
    return (observed - chance) / (1.0 - chance)


def inter_annotator(gold: Iterable[Annotation]) -> dict[str, float]:
    """Raw agreement and Light's kappa over the gold pairs answered (not skipped) by two or more annotators."""
    by_pair: dict[str, dict[str, str]] = defaultdict(dict)
    for a in gold:
        if a.label != "skip":
            by_pair[a.pair_id][a.annotator] = a.label
    agree = compared = 0
    for labels in by_pair.values():
        for x, y in itertools.combinations(sorted(labels), 2):
            compared += 1
            agree += labels[x] == labels[y]
    if not compared:
        return {}
    out = {"human/inter_annotator_agreement": agree / compared, "human/inter_annotator_comparisons": float(compared)}
    names = sorted({n for labels in by_pair.values() for n in labels})
    kappas = []
    for x, y in itertools.combinations(names, 2):
        common = [labels for labels in by_pair.values() if x in labels and y in labels]
        k = cohen_kappa([c[x] for c in common], [c[y] for c in common])
        if k is not None:
            kappas.append(k)
    if kappas:
        out["human/inter_annotator_kappa"] = float(np.mean(kappas))
    return out


def _latency(values: list[float], prefix: str) -> dict[str, float]:
    if not values:
        return {}
    return {f"{prefix}latency_s_median": float(np.median(values)), f"{prefix}latency_s_p90":
            float(np.percentile(values, 90))}


def summarise(annotations: Sequence[Annotation], target: Sequence[tuple[str, bool]] = ()) -> dict[str, float]:
    """The ``human/...`` metrics of one study.

    Args:
      annotations: every answer people gave in it (LabelQueue.annotations).
      target: (annotator, agreed) for each ordinary pair a person answered left/right/equal, from the trial, which
        knows the target returns of the pairs it asked (the queue stores no rewards).
    """
    out: dict[str, float] = {"human/answers": float(len(annotations))}
    names = sorted({a.annotator for a in annotations} | {n for n, _ in target})
    out["human/annotators"] = float(len(names))
    out.update(_latency([a.latency_s for a in annotations if a.latency_s is not None], "human/"))
    gold = [a for a in annotations if a.expected is not None]
    scored = [a for a in gold if a.label != "skip"]
    if scored:
        out["human/gold_answers"] = float(len(scored))
        out["human/gold_agreement"] = float(np.mean([a.label == a.expected for a in scored]))
    if target:
        out["human/target_agreement"] = float(np.mean([ok for _, ok in target]))
    out.update(inter_annotator(gold))
    for name in names:
        key = f"human/annotator/{metric_name(name)}/"
        mine = [a for a in annotations if a.annotator == name]
        out[f"{key}answers"] = float(len(mine))
        out.update(_latency([a.latency_s for a in mine if a.latency_s is not None], key))
        g = [a for a in scored if a.annotator == name]
        if g:
            out[f"{key}gold_agreement"] = float(np.mean([a.label == a.expected for a in g]))
        t = [ok for n, ok in target if n == name]
        if t:
            out[f"{key}target_agreement"] = float(np.mean(t))
    return out
