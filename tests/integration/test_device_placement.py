"""GPUs through Ray: the roles that compute reserve them in the trial's placement group (fractions share a
card), and resources.device cuda without a reservation is refused before anything starts."""

from __future__ import annotations

import pytest

from flora.config import trial_config
from flora.errors import ConfigError
from orchestration.ray_roles import COORDINATOR, LEARNER, ORACLE, check_devices, role_resources, trial_bundles


def test_fractional_gpus_reach_the_learner_and_coordinator_bundles():
    res = trial_config(**{"resources.learner_gpus": 0.5, "resources.coordinator_gpus": 0.25,
                          "resources.env_workers": 2}).resources
    bundles = trial_bundles(res)
    assert bundles[LEARNER]["GPU"] == 0.5 and bundles[COORDINATOR]["GPU"] == 0.25
    assert all("GPU" not in b for i, b in enumerate(bundles) if i not in (LEARNER, COORDINATOR))
    opts = role_resources(res)
    assert opts[LEARNER]["num_gpus"] == 0.5 and opts[COORDINATOR]["num_gpus"] == 0.25
    assert "num_gpus" not in opts[ORACLE]


def test_no_gpu_is_reserved_unless_asked():
    assert all("GPU" not in b for b in trial_bundles(trial_config().resources))


@pytest.mark.parametrize("sets,key", [
    ({"resources.device": "cuda"}, "resources.learner_gpus"),
    ({"resources.device": "cuda", "resources.learner_gpus": 1, "mode": "online"}, "resources.coordinator_gpus"),
])
def test_cuda_without_a_reservation_is_refused_naming_the_key(sets, key):
    with pytest.raises(ConfigError) as err:
        check_devices(trial_config(**sets))
    assert err.value.key == key


def test_auto_and_reserved_cuda_pass():
    check_devices(trial_config())
    check_devices(trial_config(**{"resources.device": "cuda", "resources.learner_gpus": 0.5}))
    check_devices(trial_config(**{"resources.device": "cuda", "resources.learner_gpus": 0.5,
                                  "resources.coordinator_gpus": 0.5, "mode": "online"}))
