"""flora.hardware's device choice: resources.device auto | cpu | cuda, and bf16 per device.

The compute on a GPU is tested by the skipped-here tests of test_device_reward.py and test_device_agent.py,
which run where torch sees a CUDA device; these run everywhere."""

from __future__ import annotations

import pytest
import torch

from flora import hardware
from flora.config import trial_config
from flora.errors import ConfigError

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")


def test_cpu_is_always_the_cpu():
    assert hardware.resolve_device("cpu") == torch.device("cpu")


def test_auto_is_a_visible_gpu_else_the_cpu():
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert hardware.resolve_device("auto").type == want
    assert trial_config().resources.device == "auto"


@no_cuda
def test_cuda_without_a_visible_gpu_names_the_key():
    with pytest.raises(ConfigError, match=r"resources\.device: cuda was asked for"):
        hardware.resolve_device("cuda")


@no_cuda
def test_auto_follows_what_ray_shows_the_role(monkeypatch):
    """Ray hides GPUs from an actor that reserved none (CUDA_VISIBLE_DEVICES=''): auto is then the CPU. torch reads
    the variable when CUDA initialises, so the check runs in a fresh interpreter."""
    import subprocess
    import sys

    code = "from flora.hardware import resolve_device; print(resolve_device('auto'))"
    out = subprocess.run([sys.executable, "-c", code], env={**__import__("os").environ, "CUDA_VISIBLE_DEVICES": ""},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "cpu"


def test_an_unknown_device_is_refused_by_the_config_and_by_the_resolver():
    with pytest.raises(ConfigError, match=r"resources\.device: must be 'auto', 'cpu' or 'cuda', got 'tpu'"):
        trial_config(**{"resources.device": "tpu"})
    with pytest.raises(ConfigError, match="resources.device"):
        hardware.resolve_device("tpu")


def test_bf16_on_the_cpu_is_the_cpu_rule(monkeypatch):
    monkeypatch.delenv("FLORA_BF16", raising=False)
    cpu = torch.device("cpu")
    assert hardware.bf16_on(cpu, True) == hardware.use_bf16(True) and hardware.bf16_on(cpu, False) is False
    monkeypatch.setenv("FLORA_BF16", "off")
    assert hardware.bf16_on(cpu, True) is False


def test_autocast_is_a_no_op_unless_enabled():
    x = torch.ones(2, 2)
    with hardware.autocast(torch.device("cpu"), False):
        assert (x @ x).dtype == torch.float32
    with hardware.autocast(torch.device("cpu"), True):
        assert (x @ x).dtype == torch.bfloat16
