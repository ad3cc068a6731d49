"""The online trial: SAC + PEBBLE + FLoRA's Algorithm 1 on a live env.

``OnlineTrial(cfg, roles, sink).run()`` returns the JSON-able result of one run. Like the offline
:class:`flora.trial.TrialCoordinator` it reaches its reward learner, oracle and evaluation workers
only through a :class:`flora.roles.RoleFactory`, so the same code runs inline and on Ray. The
training env, the agent and the replay buffer live here, in the coordinator: one SAC update per env
step leaves no room for a process hop per step (RLlib's local env runner does the same).

Algorithm 1 (FLoRA, Marta, Holk et al. 2025, on PEBBLE's schedule, Lee et al. 2021), for
``online.reward = learned``:
  1. ``seed_steps`` uniform random actions, no updates;
  2. ``unsup_steps`` of PEBBLE state-entropy pretraining (k-NN reward, :mod:`flora.agents.entropy`);
  3. at ``online.start`` the first feedback round (always uniform sampling, as the reference), then
     relabel the whole buffer, reset the critic and run ``reset_updates`` SAC updates;
  4. every M steps while budget remains: one :class:`flora.loop.PreferenceLoop` round over the recent
     episodes (n queries selected, labelled by the oracle (original + style), one learner update through the
     method's (adapter, scheme)), then relabel the whole buffer;
  5. continue to ``steps``. ψ0 = ``psi0.path`` (frozen under a LoRA adapter), or a fresh ensemble
     (PEBBLE from scratch, full adapter).
``fixed`` runs 1-3 with a round of no queries and never changes the reward: SAC on ψ0 = ``psi0.path`` as it is
(a composition of style adapters, flora.compose). ``original`` / ``target`` rewards skip 2-4 and train SAC on
the true reward (the SAC check / the upper bound of adaptation).

Evaluation every ``eval_every`` steps runs the deterministic policy in the env workers (never the
training env, whose RNG stream it would shift) and logs
``eval/original_return``, ``eval/style_return``, ``eval/success_rate`` (percent, Meta-World) and
``eval/learned_return`` at x = env step.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from flora.agents.entropy import RunningMeanStd, knn_distance
from flora.agents.replay import ReplayBuffer
from flora.agents.sac import SAC, SACParams
from flora.config import PAPER_FEEDBACK_EVERY, TrialConfig, to_dict
from flora.envs import registry
from flora.errors import DataError
from flora.hardware import resolve_device
from flora.loop import PreferenceLoop, RecentEpisodes, round_sizes
from flora.metrics import MetricSink, NullSink
from flora.online import checkpoint as ckpt
from flora.online import human
from flora.online.pretrain import SCRATCH, psi0_online_dir
from flora.pretrain import PSI0_ROLE
from flora.progress import Meter, Progress
from flora.rewards.checkpoint import resolve_psi0
from flora.roles import InlineRoles, LearnerSpec, Oracle, OracleSpec, RewardLearner, RoleFactory, WorkerSpec
from flora.seeding import Streams


def feedback_schedule(cfg: TrialConfig, suite: str) -> list[int]:
    """Env steps at which feedback rounds happen (round i asks ``round_sizes(budget, rounds)[i]``)."""
    o = cfg.online
    every = o.feedback_every
    if not every:
        every = (PAPER_FEEDBACK_EVERY[suite] if cfg.agent.preset in ("paper", "authors")
                 else max(1, (o.steps - o.start) // cfg.query.rounds))
    return [s for s in (o.start + i * every for i in range(cfg.query.rounds)) if s < o.steps]


def sac_params(cfg: TrialConfig, obs_dim: int, act_dim: int, suite: str) -> SACParams:
    return SACParams(obs_dim=obs_dim, act_dim=act_dim, **cfg.agent.resolved(suite))


class OnlineTrial:
    """One online run. ``run_dir`` (optional) receives checkpoints; ``resume`` continues from its last one."""

    # set in _build: None unless the reward is learned (the oracle also until the first feedback round)
    learner: RewardLearner | None
    oracle: Oracle | None

    def __init__(self, cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                 progress: Progress = False, run_dir: str | Path | None = None, resume: bool = False,
                 role: str = "trial"):
        self.cfg, self.roles, self.sink = cfg, roles or InlineRoles(), sink or NullSink()
        # Every stream is keyed by (cfg.seed, role): ψ0's PEBBLE run passes role "psi0", so a trial at seed 0
        # never replays the run that pretrained its ψ0 (same SAC init, same random actions).
        self.streams = Streams(cfg.seed, role)
        self.progress, self.resume = progress, resume
        # optional callback(trial) before the roles are released (pretrain keeps ψ)
        self.on_finish: Callable[[OnlineTrial], None] | None = None
        self.psi0_dir = ""
        self.run_dir = Path(run_dir) if run_dir else None
        if resume and self.run_dir is None:
            raise DataError("--resume needs the run directory of the interrupted run (--out)")
        self.spec = registry.spec(cfg.env.name)
        self.style = cfg.style_name
        self.learned = cfg.online.reward in ("learned", "fixed")  # SAC on a learned reward model
        self.schedule = feedback_schedule(cfg, self.spec.suite) if cfg.online.reward == "learned" else []
        self.sizes = round_sizes(cfg.query.budget, cfg.query.rounds)[:len(self.schedule)]
        if cfg.online.reward == "fixed":
            # One round of no queries at PEBBLE's first fit: the buffer is labelled by ψ0 = psi0.path and the critic
            # reset there, as after a first reward fit, and the reward never changes again.
            self.schedule, self.sizes = [cfg.online.start], [0]

    # ------------------------------------------------------------------ setup
    def _build(self) -> None:
        from flora.rewards.identity import check_psi0

        c, s = self.cfg, self.spec
        if self.learned:
            check_psi0(c)  # before the replay buffer, env and SAC are built: a named ψ0 must be this trial's
        # Auto (0) is one thread here, not every core: SAC's batch reductions split across threads, so unlike the
        # reward learner's its numbers depend on the count (a 256-wide cheetah run on 1 and on 2 threads differs
        # within 800 updates), and one fixed count keeps an inline run equal to the same run on Ray.
        threads = c.resources.learner_threads or 1
        # the agent and its buffer share one device, so batches never cross; the CPU keeps its old code paths
        self.device = resolve_device(c.resources.device)
        self.agent = SAC(sac_params(c, s.obs_dim, s.act_dim, s.suite), self.streams.seed("agent"), threads=threads,
                         device=self.device)
        self.buffer = ReplayBuffer(c.online.steps, s.obs_dim, s.act_dim, s.styles, self.style, device=self.device)
        self.env = registry.make(s.name, self.streams.seed("train-env"))
        self.qpos = human.qpos_log(c, self.buffer, self.env)  # None unless a person must see the pairs
        self.act_rng = self.streams.rng("seed-actions")
        self.query_rng = self.streams.rng("queries")
        self.batch_gen = torch.Generator().manual_seed(self.streams.seed("batches"))
        self.ent_stats = RunningMeanStd()
        self.learner = self.oracle = None
        self.labels_before = 0  # labels spent before a resume (the rebuilt oracle holds the rest)
        if self.learned:
            psi0 = c.psi0.path
            if psi0 == SCRATCH:
                psi0 = ""  # LearnerSpec: "" = a freshly initialised ensemble
            elif not psi0:
                psi0 = str(psi0_online_dir(c, self.roles, self.progress))
            else:
                psi0 = str(resolve_psi0(psi0, env=s.name))
            self.psi0_dir = psi0
            d_orig = Path(psi0) / "d_orig.npz" if psi0 else None
            self.learner = self.roles.learner(LearnerSpec(
                psi0, s.obs_dim + s.act_dim, c.adapter_kind, c.scheme_kind, c.reward, c.adapter, c.scheme,
                c.query.segment, seed=self.streams.seed("learner"), threads=threads,
                d_orig_path=str(d_orig) if d_orig is not None and d_orig.exists() else "",
                device=c.resources.device))  # as asked: the learner's process resolves it against its own GPUs
            if psi0:  # a ψ0 to compare with (not PEBBLE from scratch): score the reward as the offline tier does
                self._reward_eval_setup()
        n = c.resources.env_workers
        self.workers = self.roles.env_workers([WorkerSpec(s.name, self.streams.seed("eval"), i) for i in range(n)])
        self.step = self.episode = self.rounds_done = 0
        self.fit_done = False
        self.curve: list[dict[str, float]] = []
        self.history: list[dict[str, float]] = []

    def _make_oracle(self, budget: int, seed: int, first_round: int = 0) -> None:
        c = self.cfg
        if c.oracle.kind == "human":  # the study this run and every resume of it ask in, from round first_round on
            spec = human.oracle_spec(c, max(1, budget), seed, self.spec.name, self.style, first_round)
        else:
            spec = OracleSpec(c.oracle, max(1, budget), seed, style_weight=c.env.style_weight)
        self.oracle = self.roles.oracle(spec)

    @property
    def labels_used(self) -> int:
        return self.labels_before + (int(self.oracle.used) if self.oracle is not None else 0)

    # ------------------------------------------------------------------ rewards
    def _reward_eval_setup(self) -> None:
        """The offline tier's held-out pairs and EPIC coverage set of this task's bank (built once, cached), and
        ψ0's scores on them: every evaluation then reports the learned reward's accuracy, EPIC distances,
        retention and style gain on one fixed set, comparable across methods, seeds and the offline tier."""
        from flora.trial import TrialCoordinator

        shared = TrialCoordinator(self.cfg, self.roles, progress=self.progress)
        _, _, held = shared.load_bank()
        self._shared, self._eval_data = shared, shared.eval_data(held)
        self._psi0_scores = shared.evaluate(self.learner, self._eval_data)  # a fresh adapter is ψ0 exactly
        self._psi0_canon = shared.canon(self.learner, self._eval_data)

    def _reward_metrics(self) -> dict[str, float]:
        from flora.rewards.evaluation import relative_to_psi0

        after = self._shared.evaluate(self.learner, self._eval_data, self._psi0_canon)
        return {f"reward/{k}": v for k, v in {**after, **relative_to_psi0(after, self._psi0_scores)}.items()}

    def _infer(self, inputs: np.ndarray) -> np.ndarray:
        assert self.learner is not None  # only called on learned-reward trials
        return np.asarray(self.learner.reward(inputs, bf16=self.cfg.reward.bf16), np.float32)

    def _relabel(self) -> float:
        t0 = time.perf_counter()
        self.buffer.relabel(self._infer, chunk=50_000)
        return time.perf_counter() - t0

    def _feedback(self) -> dict[str, float]:
        """Round ``rounds_done`` of Algorithm 1 (step 3 or 4); returns its metrics."""
        c = self.cfg
        i = self.rounds_done
        if self.oracle is None:
            self._make_oracle(c.query.budget, self.streams.seed("teacher"))
        assert self.oracle is not None  # _make_oracle just set it
        eps = [e for e in self.buffer.episodes() if e[2] == self.spec.episode_len]
        if eps:
            mean_ret = float(np.mean([float(self.buffer.original[r:r + n].sum()) for _, r, n in eps]))
        else:  # no episode has ended yet (short configs only): the per-step mean scaled up, as the offline tier
            mean_ret = float(self.buffer.original[:self.buffer.size].mean()) * self.spec.episode_len
        self.oracle.set_thresholds(mean_ret, c.query.segment, self.spec.episode_len)
        n = min(self.sizes[i], int(self.oracle.remaining))
        metrics: dict[str, float] = {}
        if n > 0:
            oracle = self.oracle if self.qpos is None else human.ShowPhysics(self.oracle, self.buffer, self.qpos)
            loop = PreferenceLoop.from_config(c, self.learner, oracle,
                                              RecentEpisodes(self.buffer, c.online.query_episodes), self.query_rng)
            # PEBBLE's first reward fit samples its queries uniformly (rll-research/BPref, train_PEBBLE.py)
            metrics = loop.round(n, selector="uniform" if i == 0 else None).metrics
        metrics["online/relabel_s"] = self._relabel()
        if not self.fit_done:
            self.fit_done = True
            self.agent.reset_critic()  # PEBBLE: new Q after the first reward fit; actor and α kept
            for _ in range(c.online.reset_updates):
                self.agent.update(self.buffer.sample(self.agent.p.batch, self.batch_gen))
        self.rounds_done += 1
        metrics["pref/labels_used"] = float(self.labels_used)
        self.history.append({"step": float(self.step), **metrics})
        return metrics

    # ------------------------------------------------------------------ one env step + one update
    def _env_step(self, obs: np.ndarray) -> tuple[np.ndarray, bool]:
        c = self.cfg
        if self.step < c.online.seed_steps:
            a = self.act_rng.uniform(-1.0, 1.0, self.spec.act_dim).astype(np.float32)
        else:
            a = self.agent.act(obs)
        nxt, r, terminated, truncated, info = self.env.step(a)
        styles = info["styles"]
        style = styles[self.style]
        reward = None
        if c.online.reward == "original":
            reward = r
        elif c.online.reward == "target":
            reward = r + c.env.style_weight * style
        self.buffer.add(obs, a, nxt, terminated, info["original"], [styles[n] for n in self.buffer.style_names],
                        self.episode, self.env.t - 1, reward, info["success"], episode_end=terminated or truncated)
        if self.qpos is not None:
            self.qpos.add(self.buffer, self.env.mj()[1].qpos)  # after the step, as the styles and a bank's physics
        self._ep_orig += info["original"]
        self._ep_style += style
        return nxt, bool(terminated or truncated)

    def _update(self) -> dict[str, float] | None:
        c = self.cfg
        if self.step <= c.online.seed_steps:
            return None
        if self.learned and not self.fit_done:
            if c.online.unsup_steps == 0:
                return None
            batch = self.buffer.sample_any(self.agent.p.batch, self.batch_gen)
            r = knn_distance(batch.obs, self.buffer.obs[:self.buffer.size], k=c.online.knn_k)
            self.ent_stats.update(r)
            return self.agent.update(batch._replace(reward=r / max(self.ent_stats.std, 1e-8)))
        if self.learned and self.buffer.total - self.buffer.labelled >= c.online.label_every:
            self.buffer.set_rewards(self._infer(self.buffer.pending_inputs()))
        if self.buffer.ready == 0:  # resumed without a stored buffer: wait for the first labelled block
            return None
        return self.agent.update(self.buffer.sample(self.agent.p.batch, self.batch_gen))

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self) -> dict[str, float]:
        c = self.cfg
        weights = self.agent.actor_numpy()
        k = len(self.workers)
        per = [c.online.eval_episodes // k + (1 if i < c.online.eval_episodes % k else 0) for i in range(k)]
        # every worker's episodes at once on Ray; results in worker order either way
        per_worker = self.workers.foreach("evaluate", [(i, (weights, n, self.step)) for i, n in enumerate(per) if n > 0])
        trajs = [t for episodes in per_worker for t in episodes]
        out = {"eval/original_return": float(np.mean([t.original.sum() for t in trajs])),
               "eval/style_return": float(np.mean([t.styles[self.style].sum() for t in trajs]))}
        if self.spec.suite == "metaworld":
            out["eval/success_rate"] = 100.0 * float(np.mean([t.success.any() for t in trajs]))
        if self.learned:
            x = np.concatenate([np.concatenate([t.obs, t.act], 1) for t in trajs]).astype(np.float32)
            r = self._infer(x)
            lens = np.cumsum([0] + [len(t) for t in trajs])
            out["eval/learned_return"] = float(np.mean([r[a:b].sum() for a, b in zip(lens[:-1], lens[1:])]))
            if self.psi0_dir:
                out.update(self._reward_metrics())
        return out

    # ------------------------------------------------------------------ checkpoints
    def _save(self) -> None:
        c = self.cfg
        meta = {"config": to_dict(c), "step": self.step, "episode": self.episode, "rounds_done": self.rounds_done,
                "fit_done": self.fit_done, "labels_used": self.labels_used, "curve": self.curve,
                "history": self.history, "ent_stats": self.ent_stats.state_dict(),
                "act_rng": self.act_rng.bit_generator.state, "query_rng": self.query_rng.bit_generator.state,
                "batch_gen": self.batch_gen.get_state().tolist()}
        adapter = prefs = None
        if self.learner is not None:
            adapter, prefs = self.learner.get_state(), self.learner.labelled_set()
        assert self.run_dir is not None  # run() saves only with a run directory
        buffer = self.buffer.state_dict() if c.online.checkpoint_buffer else None
        if buffer is not None and self.qpos is not None:
            buffer[human.QPOS] = self.qpos.state(self.buffer)
        ckpt.save(self.run_dir, meta, self.agent.state_dict(), adapter, prefs, buffer)

    def _restore(self) -> None:
        c = self.cfg
        assert self.run_dir is not None  # __init__ refuses resume without one
        state = ckpt.load(self.run_dir, to_dict(c))
        m = state["meta"]
        self.agent.load_state_dict(state["agent"])
        self.step, self.episode, self.rounds_done = int(m["step"]), int(m["episode"]), int(m["rounds_done"])
        self.fit_done = bool(m["fit_done"])
        self.curve, self.history = list(m["curve"]), list(m["history"])
        self.ent_stats.load_state_dict(m["ent_stats"])
        self.act_rng.bit_generator.state = m["act_rng"]
        self.query_rng.bit_generator.state = m["query_rng"]
        self.batch_gen.set_state(torch.tensor(m["batch_gen"], dtype=torch.uint8))
        if state["buffer"] is not None:
            self.buffer.load_state_dict(state["buffer"])
            if self.qpos is not None and human.QPOS in state["buffer"]:
                self.qpos.load(state["buffer"][human.QPOS])
        if self.learner is not None and state["adapter"] is not None:
            self.learner.resume(state["adapter"], state["preferences"])
        self.labels_before = int(m["labels_used"])
        if self.learned and self.labels_before:
            # The budget already spent stays spent: the new teacher holds only what is left.
            # A human one goes on in its study at the first round not finished (finished ones are never re-run).
            self._make_oracle(c.query.budget - self.labels_before,
                              self.streams.seed("teacher-resume", self.labels_before),
                              human.rounds_asked(self.sizes, self.rounds_done))

    # ------------------------------------------------------------------ the run
    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        c = self.cfg
        self._build()
        if self.resume:
            self._restore()
        stage = f"{'pretrain ψ0' if self.streams.role == PSI0_ROLE else 'train'} {self.spec.name}"
        bar = Meter(self.progress, stage, c.online.steps, unit="step", initial=self.step, every=1000)
        ckpt_every = c.online.checkpoint_every or c.online.eval_every
        next_ckpt = (self.step // ckpt_every + 1) * ckpt_every
        sac_acc: dict[str, float] = {}
        n_acc = 0
        while self.step < c.online.steps:
            obs, _ = self.env.reset(seed=self.streams.seed("train-env", self.episode))
            self._ep_orig = self._ep_style = 0.0
            done = False
            # One record per step: the sweep controller averages replicates per (step, record), so a
            # second log at the same step would replace the first (sweeps.report.StepMeans).
            record: dict[str, float] = {}
            while not done and self.step < c.online.steps:
                obs, done = self._env_step(obs)
                self.step += 1
                bar.update(1)
                record = {}
                if self.rounds_done < len(self.schedule) and self.step >= self.schedule[self.rounds_done]:
                    record.update(self._feedback())
                m = self._update()
                if m:
                    for k, v in m.items():
                        sac_acc[k] = sac_acc.get(k, 0.0) + v
                    n_acc += 1
                if self.step % c.online.eval_every == 0 or self.step == c.online.steps:
                    ev = self._evaluate()
                    self.curve.append({"step": float(self.step), **ev})
                    record.update(ev)
                    bar.set_postfix(ret=f"{ev['eval/original_return']:.0f}", style=f"{ev['eval/style_return']:.0f}")
                if record and not (done or self.step >= c.online.steps):
                    self.sink.log(record, step=self.step)  # else it joins the episode's record below
            train = {"train/original_return": self._ep_orig, "train/style_return": self._ep_style,
                     "train/episode": float(self.episode)}
            if n_acc:
                train.update({k: v / n_acc for k, v in sac_acc.items()})
            sac_acc, n_acc = {}, 0
            self.sink.log({**record, **train}, step=self.step)
            self.episode += 1
            # checkpoints at episode boundaries only: a resumed run starts a fresh, seeded episode
            if self.run_dir is not None and (self.step >= next_ckpt or self.step >= c.online.steps):
                self._save()
                next_ckpt = (self.step // ckpt_every + 1) * ckpt_every
        bar.close()
        return self._result(time.perf_counter() - t0)

    def _result(self, wall: float) -> dict[str, Any]:
        c = self.cfg
        final = {k: v for k, v in self.curve[-1].items() if k != "step"} if self.curve else {}
        if self.oracle is not None:  # a human oracle's annotator measurements (human/...); nothing when scripted
            final.update(self.oracle.summary())
        result: dict[str, Any] = {
            "mode": "online",
            "config": to_dict(c),
            "method": c.method_name if c.online.reward == "learned" else f"sac/{c.online.reward}",
            "adapter": c.adapter_kind if c.online.reward == "learned" else "",
            "scheme": c.scheme_kind if c.online.reward == "learned" else "",
            "style": self.style,
            "metrics": final,
            "curve": self.curve,
            "rounds": self.history,
            "feedback_steps": self.schedule,
            "trainable_params": int(self.learner.trainable_params()) if self.learner is not None else 0,
            "labels_used": self.labels_used,
            "env_steps": self.step,
            "wall_s": wall,
            "steps_per_s": self.step / wall if wall > 0 else math.nan,
        }
        if self.on_finish is not None:
            self.on_finish(self)
        result["psi0"] = {"path": self.psi0_dir}
        if self.learned and self.psi0_dir:
            result["psi0"]["metrics"] = self._psi0_scores
        if self.learner is not None:
            from flora.trial import REWARD_STATE

            result[REWARD_STATE] = self.learner.reward_state()  # numpy: stored as a checkpoint, not as JSON
        from flora.envs.video import POLICY_STATE

        if self.run_dir is None and self.streams.role != PSI0_ROLE:
            # The final actor, for a sweep to log as policy/seed<k> (its report's clips). A run with a run
            # directory already keeps it in its checkpoint (flora render --run), and ψ0's PEBBLE run is no policy
            # anyone watches; numpy, stored as files, not as JSON.
            result[POLICY_STATE] = self.agent.actor_numpy()
        for role in [self.learner, self.oracle, self.workers]:
            if role is not None:
                self.roles.release(role)
        return result


def run_online_trial(cfg: TrialConfig, roles: RoleFactory | None = None, sink: MetricSink | None = None,
                     progress: Progress = False, run_dir: str | Path | None = None, resume: bool = False) -> dict[str, Any]:
    """One online trial; see :class:`OnlineTrial`."""
    return OnlineTrial(cfg, roles, sink, progress, run_dir, resume).run()

