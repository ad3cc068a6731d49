"""A preallocated replay buffer that also serves preference queries.

Rows are written in env-step order by one training env. Each row keeps what SAC needs (obs, act,
next_obs, not_done, the reward the agent trains on) and what the oracle needs (the true original
and style rewards), so "segments from recent episodes" are cut from the same memory. Query
candidates come from the most recent *complete* episodes only, as B-Pref's FIFO of the last 100
episodes that ``get_queries`` never cuts from the episode still running (rll-research/BPref
``reward_model.py``, ``add_data`` / ``get_queries``); see :meth:`ReplayBuffer.query_episodes`.

Rewards are *lazy*: a row is sampleable only once its training reward is set (``ready``). The
learned-reward loop sets rewards in blocks with one batched inference call (``set_rewards``)
instead of the reference's three single-row forward passes per env step; ``relabel`` recomputes
every row after each reward update, including after the buffer wraps (the reference's
``relabel_with_predictor`` relabels only ``[0, idx)``).

Shapes: N = capacity, D_o / D_a = observation / action sizes. Storage is float32 torch (bool / int64 for the
episode bookkeeping).

Devices (``device``): on the CPU, the default, every column is its own host tensor, exactly as before devices
existed. On a GPU the five columns an update reads (obs, act, next_obs, not_done, reward) are views of one packed
(N, 2 D_o + D_a + 2) device tensor: appending a step is one host-to-device copy of its row and a batch is one
gather. The columns only the oracle, queries and banks read (original, styles, success, episode, t) stay on the
host on every device: no update touches them, and the episode scans of every feedback round would otherwise copy
them back. Batch indices are drawn on the host from the caller's CPU Generator on every device, so the batch
stream does not depend on it. Everything that leaves the buffer (query segments, trajectories, reward inputs,
``state_dict``) is on the host.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import numpy as np
import torch

from flora.types import PairBatch, SegmentBatch


class ReplayBatch(NamedTuple):
    """A batch of transitions, tensors inside the agent: obs (B, D_o), act (B, D_a), reward (B,) (None in PEBBLE's
    unsupervised phase until the agent computes its state-entropy reward), next_obs (B, D_o), not_done (B,) with 0
    only at true terminals (time-limit ends bootstrap)."""

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor | None
    next_obs: torch.Tensor
    not_done: torch.Tensor


class ReplayBuffer:
    """Args: capacity N, obs_dim, act_dim; ``styles`` every style name of the task (S columns) and ``style``
    the one the oracle scores; ``device`` where the update columns live; ``packed`` their layout (None: packed
    off the CPU, per column on it; True on the CPU runs the GPU layout there, for tests without a GPU).
    Attributes: ``size`` rows stored, ``ready`` rows with rewards."""

    FIELDS = ("obs", "act", "next_obs", "reward", "not_done", "original", "styles", "success")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, styles: tuple[str, ...] = ("style",),
                 style: str | None = None, device: torch.device | str = "cpu", packed: bool | None = None):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        n = self.capacity
        # packed row: obs | act | next_obs | not_done | reward (last, so an unlabelled step's copy can skip it)
        self._width = 2 * self.obs_dim + self.act_dim + 2
        self._packed: torch.Tensor | None = None  # None: the CPU layout, one tensor per column
        packed = self.device.type != "cpu" if packed is None else bool(packed)
        if not packed and self.device.type != "cpu":
            raise ValueError(f"the per-column layout is the CPU's; a buffer on {self.device} is packed")
        if not packed:
            self.obs = torch.zeros(n, obs_dim)
            self.act = torch.zeros(n, act_dim)
            self.next_obs = torch.zeros(n, obs_dim)
            self.reward = torch.zeros(n)
            self.not_done = torch.zeros(n)
        else:
            self._packed = torch.zeros(n, self._width, device=self.device)
            o, a = self.obs_dim, self.act_dim
            self.obs, self.act = self._packed[:, :o], self._packed[:, o:o + a]
            self.next_obs = self._packed[:, o + a:2 * o + a]
            self.not_done, self.reward = self._packed[:, 2 * o + a], self._packed[:, 2 * o + a + 1]
        self.original = torch.zeros(n)
        self.style_names = tuple(styles)
        self.style_col = self.style_names.index(style) if style else 0
        self.styles = torch.zeros(n, len(self.style_names))
        self.success = torch.zeros(n, dtype=torch.bool)
        self.episode = torch.zeros(n, dtype=torch.int64)
        self.t = torch.zeros(n, dtype=torch.int64)
        self.total = 0  # rows ever written
        self.labelled = 0  # rows ever written whose reward is set (a prefix of `total`)
        self.closed = 0  # rows ever written up to the end of the last episode that ended (a prefix of `total`)

    @property
    def size(self) -> int:
        return min(self.total, self.capacity)

    @property
    def ready(self) -> int:
        """Rows that may be sampled: stored and with a reward (ever-written rows [total - size, labelled))."""
        return max(0, self.labelled - (self.total - self.size))

    @property
    def style(self) -> torch.Tensor:
        """(N,) the oracle's style column."""
        return self.styles[:, self.style_col]

    def add(self, obs, act, next_obs, terminated: bool, original: float, styles, episode: int, t: int,
            reward: float | None = None, success: bool = False, episode_end: bool = False) -> None:
        """Store one step; ``styles`` (S,) in ``style_names`` order. ``reward`` None leaves it unlabelled
        until :meth:`set_rewards` (learned rewards). ``episode_end``: the episode ends with this step
        (terminated or truncated), which makes it complete for :meth:`query_episodes`."""
        i = self.total % self.capacity
        if self._packed is None:
            self.obs[i] = torch.from_numpy(np.asarray(obs, np.float32))
            self.act[i] = torch.from_numpy(np.asarray(act, np.float32))
            self.next_obs[i] = torch.from_numpy(np.asarray(next_obs, np.float32))
            self.not_done[i] = 0.0 if terminated else 1.0
        else:
            self._add_packed(i, obs, act, next_obs, terminated, reward)
        self.original[i] = float(original)
        self.styles[i] = torch.as_tensor(styles, dtype=torch.float32)
        self.success[i] = bool(success)
        self.episode[i] = int(episode)
        self.t[i] = int(t)
        self.total += 1
        if episode_end:
            self.closed = self.total
        if reward is not None:
            if self.labelled != self.total - 1:
                raise RuntimeError("mixing labelled and unlabelled adds")
            if self._packed is None:  # the packed row already holds it
                self.reward[i] = float(reward)
            self.labelled = self.total

    def _add_packed(self, i: int, obs, act, next_obs, terminated: bool, reward: float | None) -> None:
        """Row ``i`` of the device storage in one host-to-device copy of the transition."""
        row = np.concatenate([np.asarray(obs, np.float32).ravel(), np.asarray(act, np.float32).ravel(),
                              np.asarray(next_obs, np.float32).ravel(),
                              np.array([0.0 if terminated else 1.0, 0.0 if reward is None else reward], np.float32)])
        if row.size != self._width:  # the per-column copies of the CPU layout catch this by shape
            raise ValueError(f"a transition of {row.size} values, expected {self._width} "
                             f"(obs {self.obs_dim}, act {self.act_dim}, next_obs {self.obs_dim}, not_done, reward)")
        w = self._width if reward is not None else self._width - 1  # unlabelled: leave the reward column alone
        assert self._packed is not None  # only called for the packed layout
        self._packed[i, :w] = torch.from_numpy(row[:w])

    def _dev(self, t: torch.Tensor) -> torch.Tensor:
        """A host tensor (indices, rewards) moved to the update columns' device; on the CPU the tensor itself."""
        return t if self._packed is None else t.to(self.device)

    def _reward_inputs(self, rows: torch.Tensor | slice) -> np.ndarray:
        """(n, D_o + D_a) host float32 reward inputs of storage ``rows`` (device indices or a slice)."""
        if self._packed is None:
            return torch.cat([self.obs[rows], self.act[rows]], 1).numpy()
        return self._packed[rows, :self.obs_dim + self.act_dim].cpu().numpy()  # obs | act are adjacent

    def _batch(self, idx: torch.Tensor, with_reward: bool) -> ReplayBatch:
        """The update columns at host storage indices ``idx``, on the storage device."""
        if self._packed is None:
            return ReplayBatch(self.obs[idx], self.act[idx], self.reward[idx] if with_reward else None,
                               self.next_obs[idx], self.not_done[idx])
        b = self._packed[idx.to(self.device)]  # one gather for every column; the indices are the only copy
        o, a = self.obs_dim, self.act_dim
        return ReplayBatch(b[:, :o], b[:, o:o + a], b[:, 2 * o + a + 1] if with_reward else None,
                           b[:, o + a:2 * o + a], b[:, 2 * o + a])

    # ------------------------------------------------------------------ rewards
    def _rows(self, first: int, last: int) -> np.ndarray:
        """Storage indices of ever-written rows [first, last)."""
        return np.arange(first, last) % self.capacity

    def pending_inputs(self) -> np.ndarray:
        """(P, D_o + D_a) reward inputs of the rows written but not yet labelled."""
        idx = torch.from_numpy(self._rows(max(self.labelled, self.total - self.size), self.total))
        return self._reward_inputs(self._dev(idx))

    def set_rewards(self, rewards: np.ndarray) -> None:
        """Label the pending rows (in :meth:`pending_inputs` order)."""
        first = max(self.labelled, self.total - self.size)
        if len(rewards) != self.total - first:
            raise ValueError(f"expected {self.total - first} rewards, got {len(rewards)}")
        self.reward[self._dev(torch.from_numpy(self._rows(first, self.total)))] = \
            self._dev(torch.from_numpy(np.array(rewards, np.float32)))
        self.labelled = self.total

    def relabel(self, reward_fn: Callable[[np.ndarray], np.ndarray], chunk: int = 8192) -> int:
        """Recompute every stored row's reward with ``reward_fn((n, D_o + D_a)) -> (n,)``; returns rows relabelled."""
        n = self.size
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            x = self._reward_inputs(slice(s, e))
            # a copy: rewards that crossed from a Ray actor arrive as read-only arrays
            self.reward[s:e] = self._dev(torch.from_numpy(np.array(reward_fn(x), dtype=np.float32)))
        self.labelled = self.total
        return n

    # ------------------------------------------------------------------ sampling
    def sample(self, batch: int, gen: torch.Generator) -> ReplayBatch:
        """A uniform batch of ready rows: obs, act, reward, next_obs, not_done."""
        n = self.ready
        if n < 1:
            raise RuntimeError("no labelled rows to sample")
        idx = torch.randint(0, n, (batch,), generator=gen)
        if self.total > self.capacity:
            idx = (idx + (self.total - self.size)) % self.capacity
        return self._batch(idx, with_reward=True)

    def sample_any(self, batch: int, gen: torch.Generator) -> ReplayBatch:
        """A uniform batch of *stored* rows, labelled or not, without rewards: PEBBLE's unsupervised phase
        computes its own (state entropy) for them."""
        idx = torch.randint(0, self.size, (batch,), generator=gen)
        return self._batch(idx, with_reward=False)

    # ------------------------------------------------------------------ preference queries
    def episodes(self) -> list[tuple[int, int, int]]:
        """Complete-or-running episodes still stored: (episode id, first storage row, length), oldest first."""
        n = self.size
        if n == 0:
            return []
        order = self._rows(self.total - n, self.total)
        ep = self.episode[torch.from_numpy(order)].numpy()
        cuts = np.flatnonzero(np.diff(ep)) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [n]])
        return [(int(ep[s]), int(order[s]), int(e - s)) for s, e in zip(starts, ends)]

    def complete_episodes(self) -> list[tuple[int, int, int]]:
        """Stored episodes that ended (``add(..., episode_end=True)``) and whose first step was not
        overwritten by a wrapped buffer: (episode id, first storage row, length), oldest first."""
        out, end = [], self.total - self.size  # `end`: ever-written index one past each episode
        for ep, first, n in self.episodes():
            end += n
            if end <= self.closed and int(self.t[first]) == 0:
                out.append((ep, first, n))
        return out

    def query_episodes(self, length: int, recent: int) -> list[tuple[int, int, int]]:
        """The episodes query segments of ``length`` steps are cut from: the last ``recent`` complete
        episodes (B-Pref's FIFO of 100), those at least ``length`` steps long.

        Only when none qualifies, i.e. before the first episode has ended, does the running episode
        serve (if it already has ``length`` steps). PEBBLE's schedule never needs that: its first round
        comes at seed + unsup = 10k steps, after 10 DMC or 20 Meta-World episodes. Short test and smoke
        configs ask before their first 1000-step episode ends, and would otherwise have nothing to ask.
        """
        eps = [e for e in self.complete_episodes()[-recent:] if e[2] >= length]
        if not eps:
            eps = [e for e in self.episodes()[-1:] if e[2] >= length]
        return eps

    def sample_pairs(self, n: int, length: int, rng: np.random.Generator, recent: int) -> PairBatch:
        """``n`` pairs of ``length``-step segments from :meth:`query_episodes` (each within one episode):
        each half picks its episodes uniformly with replacement, then a uniform start.

        Raises:
          ValueError: no episode to cut a ``length``-step segment from.
        """
        eps = self.query_episodes(length, recent)
        if not eps:
            raise ValueError(f"no stored episode has {length} steps for a query segment")
        halves = []
        for _ in range(2):
            pick = rng.integers(0, len(eps), n)
            ids = np.array([eps[k][0] for k in pick], np.int64)
            first = np.array([eps[k][1] for k in pick], np.int64)
            start = np.array([rng.integers(0, eps[k][2] - length + 1) for k in pick], np.int64)
            rows = (first[:, None] + start[:, None] + np.arange(length)[None, :]) % self.capacity
            r = torch.from_numpy(rows)
            rd = self._dev(r)
            halves.append(SegmentBatch(self.obs[rd].cpu().numpy(), self.act[rd].cpu().numpy(), self.original[r].numpy(),
                                       self.styles[r, self.style_col].numpy(), ids, start))
        return PairBatch(*halves)

    def trajectories(self) -> list:
        """Stored *complete* episodes, oldest first, as :class:`flora.types.Trajectory`: what a segment bank
        is built from (``flora pretrain --online``)."""
        from flora.types import Trajectory

        eps = self.episodes()
        full = max((n for _, _, n in eps), default=0)
        out = []
        for _, first, n in eps:
            if n < full:
                continue
            r = torch.from_numpy(self._rows(first, first + n))
            rd = self._dev(r)
            out.append(Trajectory(self.obs[rd].cpu().numpy(), self.next_obs[rd].cpu().numpy(),
                                  self.act[rd].cpu().numpy(),
                                  self.original[r].numpy(),
                                  {name: self.styles[r, j].numpy() for j, name in enumerate(self.style_names)},
                                  self.success[r].numpy()))
        return out

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Host tensors on every device (checkpoints store them as they are)."""
        n = self.size
        out: dict[str, Any] = {f: self._host(getattr(self, f)[:n]) for f in self.FIELDS + ("episode", "t")}
        out.update(total=self.total, labelled=self.labelled, closed=self.closed)
        return out

    def load_state_dict(self, state: dict) -> None:
        n = state["obs"].shape[0]
        for f in self.FIELDS + ("episode", "t"):
            col = getattr(self, f)
            # a checkpoint's state is on the host: the update columns go back to the device
            col[:n] = state[f] if col.device.type == "cpu" else torch.as_tensor(state[f]).to(col.device)
        self.total, self.labelled = int(state["total"]), int(state["labelled"])
        # checkpoints are taken at episode boundaries, so a state without the counter ended its last episode
        self.closed = int(state.get("closed", self.total))

    @staticmethod
    def _host(t: torch.Tensor) -> torch.Tensor:
        """A host copy of ``t`` (a device column's view is strided: the copy is made contiguous)."""
        return (t.clone() if t.device.type == "cpu" else t.cpu()).contiguous()
