"""`flora render`: MP4 clips of a shipped snapshot, of random actions and of an online run's agent, rendered
offscreen by MuJoCo (EGL) in a fresh process, read back frame by frame."""

from __future__ import annotations

import copy
import os
import subprocess
import sys

import pytest
import yaml

from tests.conftest import TINY_ONLINE

pytestmark = pytest.mark.e2e


def _render(*args: str, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}  # the CLI picks EGL itself
    return subprocess.run([sys.executable, "-m", "flora_cli", "render", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=300)


def _frames(path):
    import imageio.v2 as imageio

    with imageio.get_reader(path) as reader:
        return [f for f in reader], reader.get_meta_data()["fps"]


def test_snapshot_and_random_clips(tmp_path):
    p = _render("--env", "walker", "--steps", "12", "--out", "walker.mp4", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    frames, fps = _frames(tmp_path / "walker.mp4")
    assert len(frames) == 12 and frames[0].shape == (240, 320, 3) and fps == 40
    assert "snapshot at step" in p.stdout and "walker/height" in p.stdout
    assert max(float(abs(a.astype(int) - b.astype(int)).mean()) for a, b in zip(frames, frames[1:])) > 0.1, \
        "the clip must move"
    p = _render("--env", "drawer-close", "--random", "--steps", "4", "--width", "160", "--height", "120",
                "--out", "dc.mp4", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    frames, fps = _frames(tmp_path / "dc.mp4")
    assert len(frames) == 4 and frames[0].shape == (120, 160, 3) and fps == 80


def test_an_online_runs_agent_and_bad_requests(tmp_path):
    from flora_cli.main import main

    cfg = copy.deepcopy(TINY_ONLINE)
    cfg["online"]["steps"] = 600
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["train", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run")]) == 0
    p = _render("--run", "run", "--steps", "5", "--out", "agent.mp4", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "agent of run at step 600" in p.stdout and len(_frames(tmp_path / "agent.mp4")[0]) == 5
    for args, key in ((["--run", "run", "--env", "cheetah"], "--env"), (["--env", "walker", "--snapshot", "7"],
                      "--snapshot"), (["--steps", "3"], "--env"), (["--env", "walker", "--steps", "0"], "--steps")):
        p = _render(*args, "--out", "bad.mp4", cwd=tmp_path)
        assert p.returncode == 2 and key in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
        assert not (tmp_path / "bad.mp4").exists()


def test_a_banks_segment_pair_side_by_side(tmp_path):
    from flora.preferences.bank import collect_bank

    bank = collect_bank("walker-walk", 1200, "random", 0, progress=False)
    bank.save(tmp_path / "b.npz")
    p = _render("--bank", "b.npz", "--segment", "0:5", "--segment", "1:30", "--steps", "6", "--width", "160",
                "--height", "120", "--out", "pair.mp4", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    frames, fps = _frames(tmp_path / "pair.mp4")
    assert len(frames) == 6 and frames[0].shape == (120, 320, 3) and fps == 40
    left, right = frames[0][:, :160].astype(int), frames[0][:, 160:].astype(int)
    assert float(abs(left - right).mean()) > 0.5, "two different segments, not one twice"
    for bad, key in ((["--segment", "0:995"], "--segment"), (["--segment", "7"], "--segment"),
                     (["--segment", "0:1", "--segment", "0:2", "--segment", "0:3"], "--segment")):
        p = _render("--bank", "b.npz", *bad, "--steps", "6", "--out", "x.mp4", cwd=tmp_path)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and key in p.stderr, p.stderr
    assert not (tmp_path / "x.mp4").exists()
