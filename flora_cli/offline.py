"""The offline tier's commands: tasks, segment banks, ψ0 pretraining, reward scoring, ``flora adapt`` and the demo."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from flora.config import parse_sets
from flora.errors import ConfigError
from flora.files import build_dir, check_output, write_json
from flora.safe_yaml import read_mapping
from flora_cli.tracked import TrackedRun, add_tracking_args


# ------------------------------------------------------------------------------------ env / bank
def cmd_env_list(args: argparse.Namespace) -> int:
    from flora.envs.listing import format_env_list

    print(format_env_list())
    return 0


def cmd_bank_collect(args: argparse.Namespace) -> int:
    from flora.config import trial_config
    from flora.preferences.bank import cli_collect

    # the flags are TrialConfig fields: the one validation pass bounds them before anything runs
    trial_config({"env": {"name": args.env}, "bank": {"steps": args.steps, "policy": args.policy, "agents": args.agents,
                                                      "seed": args.seed}})
    check_output(args.out, "--out")
    return cli_collect(args.env, args.steps, args.policy, args.seed, args.out, agents=args.agents)


def cmd_bank_agents(args: argparse.Namespace) -> int:
    from flora.agents.snapshots import cli_agents

    return cli_agents(args.env, args.steps, args.snapshots, args.out, args.seed, args.eval_episodes, args.set)


# ------------------------------------------------------------------------------------ reward
def cmd_reward_score(args: argparse.Namespace) -> int:
    from flora.rewards.checkpoint import cli_score

    check_output(args.out, "--out")
    return cli_score(args.psi0, args.input, args.out)


def cmd_pretrain(args: argparse.Namespace) -> int:
    if args.online:
        return _pretrain_online(args)
    if not args.bank:
        raise ConfigError("--bank", "required (or --online to pretrain ψ0 with PEBBLE on a live env)")
    from flora.config import trial_config
    from flora.preferences.bank import SegmentBank
    from flora.pretrain import pretrain_psi0
    from flora.trial import TrialCoordinator

    out = check_output(args.out, "--out", "dir")
    bank = SegmentBank.load(args.bank)
    env = bank.meta.get("env", "")
    cfg = trial_config({"env": {"name": env}, "bank": {"path": str(args.bank), "seed": args.seed},
                        "psi0": {"queries": args.queries}})
    coord = TrialCoordinator(cfg, progress=True)
    _, train, _ = coord.load_bank()
    build_dir(out, lambda tmp: pretrain_psi0(cfg, train, tmp))
    print(f"psi0 written to {out} ({args.queries} original-reward queries, D_orig stored alongside)")
    return 0


def _pretrain_online(args: argparse.Namespace) -> int:
    from flora_cli.online import online_config
    from flora.online.pretrain import pretrain_online

    if not args.env and not args.config:
        raise ConfigError("--env", "required with --online (or give --config)")
    extra = {"psi0.queries": args.queries, "bank.seed": args.seed}
    if args.env:
        extra["env.name"] = args.env
    if args.steps is not None:
        extra["psi0.online_steps"] = args.steps
    cfg = online_config(args.config, args.set, extra)
    out = check_output(args.out, "--out", "dir")
    result = build_dir(out, lambda tmp: pretrain_online(cfg, tmp, progress=True))
    m = result["metrics"]
    print(f"psi0 written to {out}: PEBBLE on {cfg.env.name}, {result['env_steps']} steps, {result['labels_used']} "
          f"original-reward labels (D_orig), eval/original_return {m.get('eval/original_return', float('nan')):.1f}; "
          f"bank.npz holds the replay buffer's complete episodes")
    return 0


# ------------------------------------------------------------------------------------ adapt
def adapt_config(args: argparse.Namespace):
    """Resolve a TrialConfig from --config YAML, the named flags and --set overrides (later wins)."""
    from flora.config import trial_config

    data = read_mapping(args.config, "--config") if args.config else {}
    flags = {"env.name": args.env, "method": args.method, "adapter.rank": args.rank, "adapter.alpha": args.alpha,
             "query.budget": args.budget, "seed": args.seed, "bank.path": args.bank, "psi0.path": args.psi0,
             "eval.alphas": args.eval_alphas, "env.style": args.style, "adapter.kind": args.adapter,
             "scheme.kind": args.scheme}
    overrides = {k: v for k, v in flags.items() if v is not None}
    if (args.adapter or args.scheme) and args.method is None:
        overrides["method"] = "custom"
    overrides.update(parse_sets(args.set))
    return trial_config(data, **overrides)


def cmd_adapt(args: argparse.Namespace) -> int:
    cfg = adapt_config(args)  # validated before anything is built or cached
    from flora.rewards.identity import check_psi0

    if args.json:
        check_output(args.json, "--json")
    if args.save_reward:
        check_output(args.save_reward, "--save-reward", "dir")
    tracked = TrackedRun.resolve(args, cfg, "adapt")
    check_psi0(cfg)  # a named ψ0 must be this trial's (env, input layout, architecture) before any work
    if tracked is None:
        return _adapt(args, cfg, None)
    with tracked.active():
        tracked.start()
        code = _adapt(args, cfg, tracked)
    tracked.report()
    return code


def _adapt(args: argparse.Namespace, cfg: Any, tracked: "TrackedRun | None") -> int:
    from flora.config import to_dict

    if args.executor == "ray":
        from orchestration.cluster import run_trial

        result = run_trial(to_dict(cfg), executor="ray")  # per-round metrics stay on the trial host
    else:
        from flora.trial import run_trial as run_here  # an offline trial, or a composition of style adapters

        result = run_here(cfg, sink=tracked.sink if tracked else None, progress=True)
    m = result["metrics"]
    before = result["psi0"]["metrics"]
    print(f"{result['method']} on {cfg.env.name} ({result['style']}), budget {cfg.query.budget}, seed {cfg.seed}: "
          f"{result['trainable_params']} trainable params/member, {result['labels_used']} labels, {result['wall_s']:.1f} s")
    for k in ("pref_acc/original", "pref_acc/target", "epic/original", "epic/target"):
        print(f"  {k:18s} psi0 {before[k]:.3f} -> adapted {m[k]:.3f}")
    print(f"  retention          {m['retention']:.3f}")
    for k in sorted(m):
        if k.startswith("by_style/"):
            print(f"  {k:38s} {m[k]:.3f}")
    for a in (result.get("compose") or {}).get("adapters", []):
        print(f"  adapter {a['name']} ({a['labels_used']} labels): {a['dir']}")
    for row in result["alpha_dial"]:
        print(f"  scale x{row['scale']:<5g} pref_acc/original {row['pref_acc/original']:.3f}  "
              f"pref_acc/target {row['pref_acc/target']:.3f}")
    from flora.trial import save_adapted_reward, split_reward_state

    if args.save_reward:
        build_dir(Path(args.save_reward), lambda tmp: save_adapted_reward(tmp, result))
        print(f"  adapted reward written to {args.save_reward} (use it as psi0.path or with flora reward score)")
    if args.json:
        write_json(Path(args.json), split_reward_state(result)[0])
    if tracked is not None:
        tracked.finish(result)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job: the quickstart sweep on a local Ray with sqlite stores, then its report and the
    per-method trade-off between keeping the task and gaining the style."""
    import sweeps

    spec = Path(sweeps.__file__).resolve().parent / "quickstart.yaml"
    from flora_cli.main import main

    # on Ray, trials reuse each other's processes (warm hosts, flora sweep run's default)
    code = main(["sweep", "run", str(spec), "--executor", args.executor] + (["--smoke"] if args.smoke else []))
    if code != 0:
        return code
    name = "quickstart-smoke" if args.smoke else "quickstart"
    code = main(["report", name, "--out", f"reports/{name}"])
    if code == 0:
        from sweeps.cli import load_study
        from sweeps.report import tradeoff_lines

        study, _ = load_study(name, None)  # the store the sweep just used: flag, environment, then default
        print(f"\nTrade-off per method ({name}): medians (range) over its trials")
        print("\n".join(f"  {line}" for line in tradeoff_lines(study)))
        print(f"\nreport: reports/{name}/index.html")
    return code


def add_parsers(sub: Any) -> None:
    """``env``, ``bank``, ``pretrain``, ``reward``, ``adapt`` and ``demo``."""
    from flora_cli.keys import key_help as k

    env = sub.add_parser("env", help="tasks").add_subparsers(dest="env_command", required=True)
    env.add_parser("list", help="print every task with its sizes and style names").set_defaults(func=cmd_env_list)

    bank = sub.add_parser("bank", help="segment banks").add_subparsers(dest="bank_command", required=True)
    bc = bank.add_parser("collect", help="roll out behaviour policies into a segment bank file")
    bc.add_argument("--env", required=True, help=k("env.name", default=False))
    bc.add_argument("--steps", type=int, required=True, help=k("bank.steps", default=False))
    bc.add_argument("--policy", default="agents", choices=["random", "noisy", "agents"], help=k("bank.policy"))
    bc.add_argument("--agents", default="", help=k("bank.agents"))
    bc.add_argument("--seed", type=int, default=0, help=k("bank.seed"))
    bc.add_argument("--out", required=True, help="the bank file to write (.npz)")
    bc.set_defaults(func=cmd_bank_collect)
    ba = bank.add_parser("agents", help="train SAC on the original reward, saving actor snapshots for agent banks")
    ba.add_argument("--env", required=True, help=k("env.name", default=False))
    ba.add_argument("--steps", type=int, required=True, help="env steps of SAC training")
    ba.add_argument("--snapshots", required=True, help="comma-separated env steps to save the actor at (0 = untrained)")
    ba.add_argument("--seed", type=int, default=0, help="seed of the SAC run (default 0)")
    ba.add_argument("--eval-episodes", type=int, default=10, help="episodes per snapshot evaluation (default 10)")
    ba.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any TrialConfig field by dotted path (agent.*: the SAC run; `flora config keys`)")
    ba.add_argument("--out", required=True, help="the snapshot set directory to write")
    ba.set_defaults(func=cmd_bank_agents)

    pt = sub.add_parser("pretrain", help="pretrain ψ0 on original-reward preferences: from a bank, or --online "
                                         "with PEBBLE on a live env")
    pt.add_argument("--bank", help="a segment bank (offline pretraining)")
    pt.add_argument("--online", action="store_true", help="run PEBBLE on --env instead")
    pt.add_argument("--env", help="with --online: " + k("env.name"))
    pt.add_argument("--steps", type=int, help="with --online: env steps (default psi0.online_steps)")
    pt.add_argument("--config", help="with --online: a YAML TrialConfig for agent/online settings")
    pt.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="with --online: any TrialConfig field")
    pt.add_argument("--queries", type=int, default=500, help=k("psi0.queries"))
    pt.add_argument("--seed", type=int, default=0, help="seed of the pretraining run (default 0)")
    pt.add_argument("--out", required=True, help="the ψ0 checkpoint directory to write")
    pt.set_defaults(func=cmd_pretrain)

    rw = sub.add_parser("reward", help="reward models").add_subparsers(dest="reward_command", required=True)
    rs = rw.add_parser("score", help="ensemble-mean reward of each row (obs||action) of an .npy file")
    rs.add_argument("--psi0", required=True, help="a flora checkpoint dir or a folder of reference reward files")
    rs.add_argument("--input", required=True, help="an .npy array of rows obs||action (float32)")
    rs.add_argument("--out", required=True, help="the .npy file of rewards to write")
    rs.set_defaults(func=cmd_reward_score)

    ad = sub.add_parser("adapt", help="one offline adaptation trial (bank and ψ0 are built on first use and cached)",
                        description="One offline trial. Each flag sets the TrialConfig key it names; every key is "
                                    "listed by `flora config keys`.")
    ad.add_argument("--config", help="a YAML TrialConfig; flags and --set override it")
    ad.add_argument("--env", help=k("env.name"))
    ad.add_argument("--style", help=k("env.style"))
    ad.add_argument("--method", help=k("method"))
    ad.add_argument("--adapter", choices=["lora", "full"], help="adapter.kind, with --scheme any pair (method custom)")
    ad.add_argument("--scheme", choices=["supervised", "surf", "cotrain"], help="scheme.kind, with --adapter any pair")
    ad.add_argument("--rank", type=int, help=k("adapter.rank"))
    ad.add_argument("--alpha", type=float, help=k("adapter.alpha"))
    ad.add_argument("--budget", type=int, help=k("query.budget"))
    ad.add_argument("--seed", type=int, help=k("seed"))
    ad.add_argument("--bank", help=k("bank.path"))
    ad.add_argument("--psi0", help=k("psi0.path"))
    ad.add_argument("--eval-alphas", dest="eval_alphas", help=k("eval.alphas") + ", e.g. 0,0.5,1,2")
    ad.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any TrialConfig field by dotted path")
    ad.add_argument("--executor", choices=["inline", "ray"], default="inline",
                    help="inline (default: in this process) or ray (the trial's roles as Ray actors)")
    ad.add_argument("--json", help="write the full result here")
    ad.add_argument("--save-reward", dest="save_reward", metavar="DIR",
                    help="write the adapted reward (ψ0 with the adapter merged in) as a flora checkpoint here")
    add_tracking_args(ad, "adapt")
    ad.set_defaults(func=cmd_adapt)

    demo = sub.add_parser("demo", help="the quickstart sweep (README's main job)")
    demo.add_argument("--smoke", action="store_true", help="2 tiny trials")
    demo.add_argument("--executor", choices=["ray", "inline"], default="ray",
                      help="ray (default: a local Ray) or inline (trials one at a time in this process)")
    demo.set_defaults(func=cmd_demo)
