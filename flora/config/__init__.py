"""Typed, validated trial configuration.

Every field is validated at construction by one schema system (pydantic, :mod:`flora.validation`, which sweep
specs use too); YAML files, ``--set key=value`` overrides and sweep ``parameters`` all name the same fields by
dotted path (``adapter.rank``, ``query.budget``), so each name exists once, with its type, range, default and
help string (``flora config keys``, docs/config.md). Errors are :class:`~flora.errors.ConfigError` carrying that
dotted path.

* :mod:`flora.config.sections` - the sections of an offline trial (task, bank, ψ0, reward, adapter, scheme, ...);
* :mod:`flora.config.online` - the SAC agent and the PEBBLE schedule of online trials;
* :mod:`flora.config.trial` - :class:`TrialConfig`, the methods table and the checks that span sections;
* :mod:`flora.config.loading` - dicts, overrides and ``--set`` to and from configs.
"""

from flora.config.loading import RENAMED, apply_overrides, config_error, flatten, from_dict, parse_sets, to_dict, \
    trial_config
from flora.config.online import AGENT_PRESETS, PAPER_FEEDBACK_EVERY, PRESETS, TRAIN_REWARDS, AgentConfig, \
    OnlineConfig
from flora.config.sections import ADAPTERS, SCHEMES, SELECTORS, AdapterConfig, BankConfig, ComposeConfig, \
    CotrainConfig, EnvConfig, \
    EvalConfig, OracleConfig, Psi0Config, QueryConfig, ResourcesConfig, RewardConfig, SchemeConfig, SurfConfig, \
    teacher_dict
from flora.config.trial import METHODS, MODES, TrialConfig

__all__ = ["ADAPTERS", "AGENT_PRESETS", "METHODS", "MODES", "PAPER_FEEDBACK_EVERY", "PRESETS", "RENAMED", "SCHEMES",
           "SELECTORS", "TRAIN_REWARDS", "AdapterConfig", "AgentConfig", "BankConfig", "ComposeConfig", "CotrainConfig", "EnvConfig",
           "EvalConfig", "OnlineConfig", "OracleConfig", "Psi0Config", "QueryConfig", "ResourcesConfig",
           "RewardConfig", "SchemeConfig", "SurfConfig", "TrialConfig", "apply_overrides", "config_error",
           "flatten", "from_dict", "parse_sets", "teacher_dict", "to_dict", "trial_config"]
