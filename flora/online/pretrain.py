"""ψ0 online: PEBBLE on the task's own reward, the online source of :mod:`flora.pretrain`'s ψ0.

``pretrain_online(cfg, out)`` runs one online trial whose feedback rounds (the preference loop of every trial,
over the replay buffer's recent episodes) train ψ0, with

* a fresh reward ensemble, the full adapter and the supervised scheme (PEBBLE from scratch: ``psi0.path =
  scratch``, method ``finetune``), so that its learner is :func:`flora.pretrain.psi0_learner_spec`'s,
* an oracle that scores the original reward only (``env.style_weight = 0``: :func:`flora.pretrain.psi0_teacher_spec`),
* ``psi0.queries`` labels over ``query.rounds`` rounds and ``psi0.online_steps`` env steps,
* the trial's agent, schedule and seed steps, seeded by ``bank.seed`` with the streams role ``psi0`` (shared
  inputs never depend on the trial's ``seed``, as in the offline tier),

and stores in ``out``: the trained ensemble as a flora checkpoint (ψ0), every label it was trained on
(``d_orig.npz``, which co-training needs), a segment bank of the replay buffer's complete episodes
(``bank.npz``: a spread of behaviour from random to trained, the offline tier's best input) and the
run's result (``pretrain.json``). Online trials with an empty ``psi0.path`` get theirs from here,
cached by content (:func:`psi0_online_dir`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from flora import cache
from flora.config import TrialConfig, to_dict, trial_config
from flora.metrics import MetricSink
from flora.pretrain import PSI0_ROLE, save_psi0
from flora.progress import Progress
from flora.roles import RoleFactory

SCRATCH = "scratch"  # psi0.path value: a freshly initialised ensemble (PEBBLE from scratch)
# bumped when the run that makes ψ0 changes (its random streams) or its cache entry's layout (3: checksummed
# entries, D_orig in the manifest), so old caches are not reused
PSI0_LAYOUT = 3


def pretrain_config(cfg: TrialConfig) -> TrialConfig:
    """The PEBBLE run that makes ψ0 for ``cfg``: everything ψ0 depends on, nothing trial-specific."""
    d = to_dict(cfg)
    d.update(mode="online", method="finetune", seed=cfg.bank.seed)
    d["adapter"] = to_dict(type(cfg.adapter)())
    d["scheme"] = to_dict(type(cfg.scheme)())
    d["psi0"] = {**d["psi0"], "path": SCRATCH}
    d["env"] = {**d["env"], "style_weight": 0.0}
    d["query"] = {**d["query"], "budget": cfg.psi0.queries}
    d["online"] = {**d["online"], "reward": "learned", "steps": cfg.psi0.online_steps}
    d["eval"] = to_dict(type(cfg.eval)())
    return trial_config(d)


def pretrain_online(cfg: TrialConfig, out: Path, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                    progress: Progress = False) -> dict[str, Any]:
    """Run :func:`pretrain_config`'s trial and write ψ0, D_orig, the bank and the result into ``out``."""
    from flora.online.trial import OnlineTrial
    from flora.preferences.bank import SegmentBank

    pcfg = pretrain_config(cfg)
    trial = OnlineTrial(pcfg, roles, sink, progress, role=PSI0_ROLE)
    saved: dict[str, Any] = {}

    def keep(t: OnlineTrial) -> None:  # before the trial releases its learner
        assert t.learner is not None  # pcfg is a learned-reward trial: _build made its learner
        saved["state"] = t.learner.get_state()
        saved["prefs"] = t.learner.labelled_set()
        saved["trajs"] = t.buffer.trajectories()

    trial.on_finish = keep
    result = trial.run()
    spec = trial.spec
    out.mkdir(parents=True, exist_ok=True)
    provenance = {"source": "flora pretrain --online", "env": spec.name, "steps": pcfg.online.steps,
                  "queries": pcfg.query.budget, "labels_used": result["labels_used"], "seed": pcfg.seed,
                  "oracle": to_dict(pcfg.oracle), "agent": to_dict(pcfg.agent)}
    save_psi0(out, saved["state"], spec, pcfg.reward, provenance, saved["prefs"])
    if saved["trajs"]:
        meta = {"env": spec.name, "source": "replay buffer of flora pretrain --online", "steps": pcfg.online.steps,
                "seed": pcfg.seed, "policy": "sac"}
        SegmentBank.from_trajectories(saved["trajs"], meta).save(out / "bank.npz")
    from flora.trial import split_reward_state

    result = split_reward_state(result)[0]  # ψ0's weights are saved above, as the checkpoint itself
    (out / "pretrain.json").write_text(json.dumps(result, default=float))
    return result


def psi0_online_dir(cfg: TrialConfig, roles: RoleFactory | None = None, progress: Progress = False) -> Path:
    """ψ0 for an online trial with an empty ``psi0.path``: pretrained once, then cached by content hash."""
    pcfg = pretrain_config(cfg)
    key = cache.key_of("psi0-online", PSI0_LAYOUT, to_dict(pcfg))
    return cache.cached_dir("psi0-online", key, lambda tmp: pretrain_online(cfg, tmp, roles, None, progress))
