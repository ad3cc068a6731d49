"""``flora env list``: the task table as text. Loads no simulator."""

from __future__ import annotations

from flora.envs import registry


def format_env_list() -> str:
    """One row per task: name, suite, obs/act sizes, episode length, styles (default first, marked *), aliases."""
    header = ("env", "suite", "obs", "act", "episode", "styles (* = default)", "aliases")
    rows = []
    for t in registry.TASKS:
        styles = [f"{s}*" if s == t.default_style else s for s in sorted(t.styles, key=lambda s: s != t.default_style)]
        rows.append((t.name, t.suite, str(t.obs_dim), str(t.act_dim), str(t.episode_len), ", ".join(styles),
                     ", ".join(t.aliases) or "-"))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(header), fmt(tuple("-" * w for w in widths)), *map(fmt, rows)])
