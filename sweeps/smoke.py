"""``--smoke``: the same sweep shrunk to two tiny trials (CI runs every bundled spec so)."""

from __future__ import annotations

from dataclasses import replace

from sweeps.checks import check_trial_configs
from sweeps.space import Dimension, grid_size, resolve, searched
from sweeps.spec import Sweep

# --smoke: tiny sizes (a probe that the whole pipeline runs); searched size parameters become these constants.
# SURF's iteration factor and pool shrink too: at its authors' sizes one SURF trial takes minutes.
_SMOKE_SURF = {"scheme.surf.iter_factor": 20, "scheme.surf.unlabelled_ratio": 2}
# bank and ψ0 large enough that ψ0 orders held-out original-reward pairs above chance (retention, the usual
# objective, is undefined otherwise): 10k steps hold out two episodes; measured ψ0 pref_acc/original with 100 labels
# 0.79 walker, 0.64 cheetah, where 3k steps and 50 labels gave 0.42 and 0.60
SMOKE_SIZES = {"bank.steps": 10_000, "psi0.queries": 100, "query.budget": 20, "query.rounds": 2, "eval.pairs": 100,
               "eval.epic_transitions": 100, **_SMOKE_SURF}
# --smoke for online sweeps: a few thousand env steps, two feedback rounds, two eval episodes.
ONLINE_SMOKE_SIZES = {"online.steps": 3000, "online.seed_steps": 500, "online.unsup_steps": 500,
                      "online.feedback_every": 0, "online.eval_every": 1000, "online.eval_episodes": 2,
                      "query.budget": 10, "query.rounds": 2, "psi0.online_steps": 2000, "psi0.queries": 10,
                      "agent.preset": "cpu", "agent.hidden": 64, "agent.batch": 64, "bank.steps": 3000,
                      "eval.pairs": 100, "eval.epic_transitions": 100, **_SMOKE_SURF}


def smoke(sweep: Sweep) -> Sweep:
    """The same sweep shrunk to 2 tiny trials (CI runs every bundled spec so): study ``<name>-smoke``, one seed,
    run_cap 2, tiny bank/ψ0/budget/eval sizes; searched size parameters become those constants."""
    sizes = ONLINE_SMOKE_SIZES if sweep.mode == "online" else SMOKE_SIZES
    dims = []
    for d in sweep.dims:
        if d.name in sizes:
            dims.append(Dimension(d.name, "constant", value=sizes[d.name], where={"value": "value"}))
        else:
            dims.append(d)
    if not searched(dims):  # keep something to sample: the first searched dimension, as it was
        first = next(d for d in sweep.dims if d.searched)
        dims = [first if d.name == first.name else d for d in dims]
    base = resolve(sweep.base, [], {k: v for k, v in sizes.items() if k not in {d.name for d in dims if d.searched}})
    # the spec it runs, as a spec (logged as the parent run's sweep.yaml): parameters by dotted name, the smoke
    # sizes in base and in the parameters they replaced, one seed, two trials
    from sweeps.space import flatten_parameters

    written = flatten_parameters(sweep.raw["parameters"])
    params = {d.name: {"value": d.value} if d.name in sizes and not d.searched else written[d.name][1] for d in dims}
    raw = {**sweep.raw, "name": f"{sweep.name}-smoke", "parameters": params, "base": base, "run_cap": 2,
           "max_concurrency": min(sweep.max_concurrency, 2),
           "description": f"--smoke of {sweep.name}: tiny sizes, one seed, two trials"}
    raw.pop("resources", None)  # merged into base above (parse_spec)
    if sweep.seeds[0] is not None:
        raw["seeds"] = list(sweep.seeds[:1])
    # smoke sizes win over a case's sizes; symbolic values of a parameter that smoke made constant go too
    cases = {k: {v: {dk: dv for dk, dv in st.items() if dk not in sizes} for v, st in t.items()}
             for k, t in sweep.cases.items() if k not in sizes}
    if cases:
        raw["cases"] = cases
    else:
        raw.pop("cases", None)
    out = replace(sweep, name=f"{sweep.name}-smoke", dims=tuple(dims), base=base, seeds=sweep.seeds[:1],
                  run_cap=2, max_concurrency=min(sweep.max_concurrency, 2), raw=raw, cases=cases)
    if sweep.method in ("grid", "bruteforce"):
        out = replace(out, run_cap=min(2, grid_size(list(dims)) or 2))
        raw["run_cap"] = out.run_cap
    check_trial_configs(out)
    return out
