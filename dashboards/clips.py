"""The clips of an online sweep's report: one short video per method, so the style each reward taught can be seen.

For each (task, method) the trial with the best first objective (the rule of Table I, :func:`dashboards.tables.
best_per`) is chosen, and the lowest seed whose final actor the controller logged (artifact ``policy/seed<k>``,
:func:`flora.envs.video.save_policy`) is rendered as ``flora render --policy`` renders it, in a child process: MuJoCo binds its
GL backend when first imported (the report's process may have imported it already, without ``MUJOCO_GL``), and a
GL driver that crashes then takes down the child, not the report. The child (``python -m dashboards.clips``) imports
only the recorder, not the command line. Every clip starts from the same episode seed
(:data:`EPISODE_SEED`), so methods are compared on the same initial state.

Clips are cached in ``OUT/clips`` by run id and seed, beside a JSON sidecar of what was rendered: a second
``flora report`` re-renders only clips whose trial, seed or settings changed. When nothing can be rendered (no
``render`` extra, no GL, no logged policies) the report says why in one line instead.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from dashboards.tables import best_per, method_key

EPISODE_SEED = 0  # the physics seed of every clip's episode, the same for every method
STEPS, WIDTH, HEIGHT = 80, 160, 120  # ~220 ms per 320x240 frame on a CPU: a small clip keeps a report quick
TIMEOUT_S = 300


@dataclass(frozen=True)
class Clip:
    """One rendered clip (``path`` under the report folder) and what its caption says."""

    method: str
    env: str
    trial: int
    run_id: str
    seed: int
    path: Path
    returns: dict[str, float]
    style: str
    steps: int
    fps: int

    @property
    def caption(self) -> str:
        style = self.returns.get(self.style)
        parts = [f"original return {self.returns.get('original', float('nan')):.1f}"]
        if style is not None:
            parts.append(f"{self.style} return {style:.1f}")
        return (f"{self.env}, trial #{self.trial} seed {self.seed}: " + ", ".join(parts)
                + f" over {self.steps} steps ({self.steps / max(self.fps, 1):.1f} s; episode seed {EPISODE_SEED})")


@dataclass
class Clips:
    """The section's content: the clips made, and a line per clip (or for all) that could not be."""

    clips: list[Clip]
    missing: list[str]


def is_online(data: Any) -> bool:
    """Whether the sweep is of the online tier (its spec says so, or a trial's result does)."""
    if data.spec.get("mode") == "online":
        return True
    return any(r.get("mode") == "online" for t in data.complete for r in t.results)


def unavailable() -> str | None:
    """Why this machine cannot render clips, or None."""
    for module, what in (("mujoco", "MuJoCo"), ("imageio", "imageio"), ("imageio_ffmpeg", "imageio-ffmpeg")):
        if importlib.util.find_spec(module) is None:
            return f"no clips: rendering needs {what} (pip install 'flora-rl[render]')"
    return None


def policy_seeds(client: Any, run_id: str) -> list[int]:
    """The seeds ``k`` of a run's ``policy/seed<k>`` artifacts."""
    try:
        listed = client.list_artifacts(run_id, "policy")
    except Exception:  # noqa: BLE001 - no artifact store: no clip, said in the page
        return []
    seeds = [re.fullmatch(r"policy/seed(\d+)", f.path) for f in listed if f.is_dir]
    return sorted(int(m.group(1)) for m in seeds if m)


def _settings(run_id: str, seed: int) -> dict[str, Any]:
    return {"run_id": run_id, "seed": seed, "episode_seed": EPISODE_SEED, "steps": STEPS, "width": WIDTH,
            "height": HEIGHT}


def _render_child(policy_dir: Path, mp4: Path, stats: Path) -> str | None:
    """One clip in a child process (:func:`main`); None when it wrote the clip, else its last error line."""
    env = dict(os.environ)
    if not env.get("DISPLAY"):
        env.setdefault("MUJOCO_GL", "egl")
    cmd = [sys.executable, "-m", "dashboards.clips", "--policy", str(policy_dir), "--steps", str(STEPS),
           "--seed", str(EPISODE_SEED), "--width", str(WIDTH), "--height", str(HEIGHT), "--out", str(mp4),
           "--json", str(stats)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"rendering took over {TIMEOUT_S} s"
    if p.returncode == 0 and mp4.is_file() and stats.is_file():
        return None
    lines = [ln.strip() for ln in p.stderr.splitlines() if ln.strip() and "%|" not in ln]
    return (lines[-1] if lines else f"flora render exited {p.returncode}")[:300]


def make_clips(data: Any, out: Path, client: Any,
               render: Callable[[Path, Path, Path], str | None] | None = None) -> Clips:
    """The clips of ``data`` (a dashboards.report.SweepData) under ``out/clips``; ``render(policy_dir, mp4,
    stats_json)`` makes one clip (returns None, or why it could not; default :func:`_render_child`)."""
    render = render or _render_child
    best = best_per(data.complete, lambda t: (t.env, t.method), data.objective)
    chosen = sorted(best.values(), key=lambda t: (t.env, method_key(t.method)))
    folder = out / "clips"
    clips: list[Clip] = []
    missing: list[str] = []
    reason = unavailable()
    for t in chosen:
        seeds = policy_seeds(client, t.run_id)
        if not seeds:
            missing.append(f"{t.method} on {t.env}: trial #{t.number} logged no policy (policy/seed<k>)")
            continue
        seed = seeds[0]
        mp4, side = folder / f"{t.run_id}-seed{seed}.mp4", folder / f"{t.run_id}-seed{seed}.json"
        want = _settings(t.run_id, seed)
        cached = _read(side)
        if not (mp4.is_file() and cached.get("settings") == want):
            if reason is not None:
                if reason not in missing:  # the same line for every method: said once
                    missing.append(reason)
                continue
            why = _render_one(client, t.run_id, seed, mp4, side, want, render)
            if why is not None:
                missing.append(f"{t.method} on {t.env}: no clip ({why})")
                continue
            cached = _read(side)
        style = str((t.results[0].get("style") if t.results else None) or t.tags.get("style", ""))
        stats = cached.get("stats", {})
        clips.append(Clip(t.method, t.env, t.number, t.run_id, seed, mp4,
                          {k: float(v) for k, v in stats.get("returns", {}).items()}, style,
                          int(stats.get("steps", STEPS)), int(stats.get("fps", 0))))
    return Clips(clips, missing)


def _read(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _render_one(client: Any, run_id: str, seed: int, mp4: Path, side: Path, want: dict[str, Any],
                render: Callable[[Path, Path, Path], str | None]) -> str | None:
    mp4.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="flora-clip-") as tmp:
        try:
            policy = Path(client.download_artifacts(run_id, f"policy/seed{seed}", tmp))
        except Exception as exc:  # noqa: BLE001 - one method without a clip, said in the page
            return f"cannot download policy/seed{seed}: {str(exc).splitlines()[0][:200]}"
        stats = Path(tmp) / "stats.json"
        why = render(policy, mp4, stats)
        if why is not None:
            return why
        # the sidecar last: a clip without one (an interrupted report) is rendered again next time
        side.write_text(json.dumps({"settings": want, "stats": _read(stats)}, sort_keys=True) + "\n")
    return None


def clip_html(clips: Clips, esc: Callable[[str], str]) -> list[str]:
    h = []
    for c in clips.clips:
        rel = f"clips/{c.path.name}"
        h.append(f"<figure class=clip id=clip-{_slug(c.env)}-{_slug(c.method)}>"
                 f"<video src=\"{esc(rel)}\" width={WIDTH * 2} height={HEIGHT * 2} controls muted loop playsinline "
                 f"preload=auto title=\"{esc(c.method)}\"></video>"
                 f"<figcaption><b>{esc(c.method)}.</b> {esc(c.caption)}</figcaption></figure>")
    h += [f"<p class=skip>{esc(m)}</p>" for m in clips.missing]
    return h


def clip_markdown(clips: Clips) -> list[str]:
    md = []
    for c in clips.clips:
        md += [f"[{c.method} clip](clips/{c.path.name}): {c.method} on {c.caption}", ""]
    md += [f"_{m}_" for m in clips.missing] + ([""] if clips.missing else [])
    return md


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "x"


def paths(clips: Clips | None) -> Sequence[Path]:
    return [c.path for c in clips.clips] if clips is not None else []


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dashboards.clips --policy DIR --out MP4 --json STATS [--steps --seed --width --height]``: one
    clip of a logged policy (the child of :func:`_render_child`), with flora's own recorder and encoder, as
    ``flora render --policy`` makes it; the clip's returns go to the JSON file for the caption."""
    import argparse

    from flora.errors import FloraError

    ap = argparse.ArgumentParser(prog="python -m dashboards.clips")
    ap.add_argument("--policy", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", required=True)
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--seed", type=int, default=EPISODE_SEED)
    ap.add_argument("--width", type=int, default=WIDTH)
    ap.add_argument("--height", type=int, default=HEIGHT)
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        from flora.envs.video import load_policy, record, write_mp4

        policy, env, label = load_policy(args.policy)
        frames, stats = record(env, policy, args.steps, args.seed, args.width, args.height)
        write_mp4(Path(args.out), frames, stats["fps"])
        Path(args.json).write_text(json.dumps({**stats, "env": env, "label": label, "seed": args.seed,
                                               "width": args.width, "height": args.height}, sort_keys=True) + "\n")
    except FloraError as exc:
        print(f"flora: error: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
