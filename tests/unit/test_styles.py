"""Style rewards on known physics states (docs/reference-notes.md, 'Style rewards')."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from flora.envs import registry
from flora.envs.styles import STYLES, bind_styles, style_values


@pytest.fixture(scope="module")
def envs():
    made = {}

    def get(name):
        if name not in made:
            made[name] = registry.make(name, 0)
            made[name].reset()
        return made[name]

    yield get
    for env in made.values():
        env.close()


def _joint_qpos(model, name):
    return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])


def test_registry_styles_all_exist():
    for task in registry.TASKS:
        assert set(task.styles) <= set(STYLES), task.name
        assert task.default_style in task.styles


def test_every_style_has_a_docstring_citing_the_reference():
    for name, binder in STYLES.items():
        assert binder.__doc__ and "'Style rewards'" in binder.__doc__ and name in binder.__doc__


def test_unknown_style_name_is_a_key_error(envs):
    model, _ = envs("walker-walk").mj()
    with pytest.raises(KeyError, match="no/such"):
        bind_styles(["no/such"], model)


def test_style_on_wrong_model_names_the_missing_part(envs):
    model, _ = envs("cheetah-run").mj()
    with pytest.raises(ValueError, match="hand"):
        STYLES["metaworld/hand_x"](model)


@pytest.mark.parametrize("height, pitch", [(1.3, 0.0), (0.9, 0.4), (0.5, -1.2), (1.1, math.pi)])
def test_walker_height_and_upright(envs, height, pitch):
    env = envs("walker-walk")
    model, data = env.mj()
    physics = env.suite_env.physics
    data.qpos[:] = 0.0
    data.qpos[_joint_qpos(model, "rootz")] = height - 1.3  # torso body sits at z = 1.3 in walker.xml
    data.qpos[_joint_qpos(model, "rooty")] = pitch
    mujoco.mj_forward(model, data)
    s = style_values(env.task.styles, model, data)
    assert s["walker/height"] == pytest.approx(height, abs=1e-9)
    assert s["walker/upright"] == pytest.approx(math.cos(pitch), abs=1e-9)
    # The reference's obs[0] (torso xmat xx) and dm_control's own accessors agree.
    assert s["walker/upright"] == pytest.approx(float(physics.torso_upright()), abs=1e-12)
    assert s["walker/upright"] == pytest.approx(float(physics.named.data.xmat["torso", "xx"]), abs=1e-9)
    assert s["walker/height"] == pytest.approx(float(physics.named.data.xpos["torso", "z"]), abs=1e-12)


@pytest.mark.parametrize("rootz, pitch", [(0.0, 0.0), (-0.2, 0.3), (0.15, -0.5)])
def test_cheetah_head_height_and_rootz(envs, rootz, pitch):
    env = envs("cheetah-run")
    model, data = env.mj()
    data.qpos[:] = 0.0
    data.qpos[_joint_qpos(model, "rootz")] = rootz
    data.qpos[_joint_qpos(model, "rooty")] = pitch
    mujoco.mj_forward(model, data)
    s = style_values(env.task.styles, model, data)
    assert s["cheetah/rootz"] == pytest.approx(rootz, abs=1e-12)
    # head geom centre at (0.6, 0, 0.1) in the torso frame (cheetah.xml), torso at z = 0.7 + rootz;
    # a rotation by pitch about +y sends (x, z) to z' = -x sin(pitch) + z cos(pitch).
    expected = 0.7 + rootz - 0.6 * math.sin(pitch) + 0.1 * math.cos(pitch)
    assert s["cheetah/head_height"] == pytest.approx(expected, abs=1e-9)
    assert s["cheetah/head_height"] == pytest.approx(float(env.suite_env.physics.named.data.geom_xpos["head", "z"]))


@pytest.mark.parametrize("height", [0.57, 0.3, 1.0])
def test_quadruped_torso_height(envs, height):
    env = envs("quadruped-walk")
    model, data = env.mj()
    data.qpos[:] = 0.0
    data.qpos[0:7] = [0.2, -0.1, height, 1.0, 0.0, 0.0, 0.0]  # free joint: position, unit quaternion
    mujoco.mj_forward(model, data)
    assert style_values(env.task.styles, model, data)["quadruped/torso_height"] == pytest.approx(height, abs=1e-9)


@pytest.mark.parametrize("name", ["button-press", "drawer-close"])
@pytest.mark.parametrize("target_x, expected", [(0.1, 0.0), (-0.2, -0.2)])
def test_metaworld_hand_x(envs, name, target_x, expected):
    env = envs(name)
    env.reset()
    mw = env.mw_env
    model, data = env.mj()
    # Drive the mocap weld to the target, as metaworld's own _reset_hand does, then read the hand body.
    target = np.array([target_x, 0.6, 0.2])
    for _ in range(60):
        data.mocap_pos[0] = target
        data.mocap_quat[0] = [1, 0, 1, 0]
        mw.do_simulation([-1, 1], mw.frame_skip)
    hand_x = float(data.body("hand").xpos[0])
    assert hand_x == pytest.approx(target_x, abs=0.02)
    value = style_values(env.task.styles, model, data)["metaworld/hand_x"]
    assert value == min(hand_x, 0.0)
    assert value == pytest.approx(expected, abs=0.02)


def test_styles_in_info_match_physics_after_the_step(envs):
    """info["styles"] is computed after the step: it equals the style of the new physics state."""
    for name in ("walker-walk", "button-press"):
        env = envs(name)
        env.reset(seed=3)
        a = np.full(env.task.act_dim, 0.5, np.float32)
        for _ in range(5):
            obs, _, _, _, info = env.step(a)
        model, data = env.mj()
        assert info["styles"] == dict(style_values(env.task.styles, model, data))
        if name == "walker-walk":  # the reference's obs[0] of s_{t+1}
            assert info["styles"]["walker/upright"] == pytest.approx(float(obs[0]), abs=1e-6)
        else:  # obs[0] = hand x (clipped to the hand space; well inside it here)
            assert info["styles"]["metaworld/hand_x"] == pytest.approx(min(float(obs[0]), 0.0), abs=1e-6)


def test_metaworld_slow_hand_is_minus_the_hands_speed(envs):
    env = envs("drawer-close")
    env.reset()
    model, data = env.mj()
    mw = env.mw_env
    for _ in range(5):  # drive the mocap weld sideways so the hand moves
        data.mocap_pos[0] = data.mocap_pos[0] + np.array([0.02, 0.0, 0.0])
        mw.do_simulation([-1, 1], mw.frame_skip)
    mujoco.mj_forward(model, data)  # positions and velocities of one instant for both computations
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacBody(model, data, jacp, jacr, hand)
    speed = float(np.linalg.norm(jacp @ data.qvel))
    value = style_values(["metaworld/slow_hand"], model, data)["metaworld/slow_hand"]
    assert speed > 0.05 and value == pytest.approx(-speed, rel=1e-6)
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["styles"]["metaworld/slow_hand"] <= 0.0
