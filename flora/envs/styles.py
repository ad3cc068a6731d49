"""Style rewards: named, documented functions of MuJoCo physics state.

The reference defines every style as a raw observation index inside ``get_custom_reward(next_obs)``
(docs/reference-notes.md, 'Style rewards'), which hides what is rewarded and silently applies the
Meta-World style to any other env. Here each style is an explicit function of the physics *after* the
step, looked up by name in :data:`STYLES`; the names are the ones in ``flora.envs.registry.TASKS``.

Every entry of :data:`STYLES` is a *binder*: ``binder(model) -> value(data) -> float``. Binding
resolves body, geom and joint names to indices once per model, so the per-step call is one array
read (the env wrapper calls it every step and must stay within 1.3x of the library step, bench/envs.py).
``model``/``data`` are the raw ``mujoco.MjModel``/``mujoco.MjData`` (dm_control: ``physics.model.ptr``
and ``physics.data.ptr``; Meta-World: ``env.model``/``env.data``).

Example::

    value = STYLES["walker/height"](physics.model.ptr)
    value(physics.data.ptr)  # torso z in metres
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import mujoco

StyleValue = Callable[[mujoco.MjData], float]
StyleBinder = Callable[[mujoco.MjModel], StyleValue]


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, style: str) -> int:
    index = mujoco.mj_name2id(model, kind, name)
    if index < 0:
        raise ValueError(f"style {style!r} needs {kind.name[5:].lower()} {name!r}, which this model lacks")
    return int(index)


# ---------------------------------------------------------------------------------------------
# dm_control walker (walker-walk)

def walker_height(model: mujoco.MjModel) -> StyleValue:
    """``walker/height``: world z of the torso body frame, in metres (linear in the torso height).

    FLoRA's walker style table row, made explicit: the paper asks the walker to change its height;
    docs/reference-notes.md, 'Style rewards': the reference used ``obs[0]`` instead (see ``walker/upright``). Equals
    ``physics.named.data.xpos['torso', 'z']`` = ``physics.torso_height()`` (standing ~1.3, fallen ~0.1).
    """
    torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, "torso", "walker/height")
    return lambda data: float(data.xpos[torso, 2])


def walker_upright(model: mujoco.MjModel) -> StyleValue:
    """``walker/upright``: cos(torso pitch) in [-1, 1]; 1 upright, -1 upside down.

    The reference's walker style ``obs[0]`` = ``orientations[0]`` = torso xmat ``xx`` (docs/reference-notes.md,
    'Style rewards'). The walker is planar (pitch about y only), so ``xx`` = ``zz`` = cos(pitch); we read ``zz``,
    which is ``physics.torso_upright()``.
    """
    torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, "torso", "walker/upright")
    return lambda data: float(data.xmat[torso, 8])


# ---------------------------------------------------------------------------------------------
# dm_control cheetah (cheetah-run)

def cheetah_head_height(model: mujoco.MjModel) -> StyleValue:
    """``cheetah/head_height``: world z of the centre of the ``head`` geom, in metres.

    The cheetah has no head body: ``head`` is a capsule geom on the torso body (cheetah.xml), so
    this reads ``geom_xpos``. It rises when the cheetah rears up and falls when it noses down
    (FLoRA paper style table; docs/reference-notes.md, 'Style rewards', for the reference's ``rootz`` variant).
    """
    head = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "head", "cheetah/head_height")
    return lambda data: float(data.geom_xpos[head, 2])


def cheetah_rootz(model: mujoco.MjModel) -> StyleValue:
    """``cheetah/rootz``: qpos of the ``rootz`` slide joint (torso height offset from 0.7 m).

    The reference's cheetah style ``obs[0]`` = ``position[0]`` = qpos ``rootz`` (docs/reference-notes.md,
    'Style rewards'; ``rootx`` is not in the observation). Kept so the reference setting can be reproduced.
    """
    joint = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "rootz", "cheetah/rootz")
    adr = int(model.jnt_qposadr[joint])
    return lambda data: float(data.qpos[adr])


# ---------------------------------------------------------------------------------------------
# dm_control quadruped (quadruped-walk)

def quadruped_torso_height(model: mujoco.MjModel) -> StyleValue:
    """``quadruped/torso_height``: world z of the torso body frame, in metres.

    docs/reference-notes.md, 'Style rewards': the reference's quadruped ``obs[0]`` is the hinge angle of
    ``yaw_front_left`` (a single hip-yaw angle, probably unintended); we use the torso height,
    the quadruped analogue of the walker height style, as the paper's table intends.
    """
    torso = _id(model, mujoco.mjtObj.mjOBJ_BODY, "torso", "quadruped/torso_height")
    return lambda data: float(data.xpos[torso, 2])


# ---------------------------------------------------------------------------------------------
# Meta-World (button-press, button-press-wall, drawer-close)

def metaworld_hand_x(model: mujoco.MjModel) -> StyleValue:
    """``metaworld/hand_x``: min(hand_x, 0), hand_x = world x of the Sawyer ``hand`` body (metres).

    The reference's Meta-World style is ``min(obs[0], 0)`` (docs/reference-notes.md, 'Style rewards'): it penalises the
    end effector left of x = 0 and is 0 otherwise (range about [-0.5, 0]). In metaworld 3.1.1,
    ``obs[0:3]`` is ``data.body('hand').xpos`` clipped to the hand space; we read the body directly.
    """
    hand = _id(model, mujoco.mjtObj.mjOBJ_BODY, "hand", "metaworld/hand_x")

    def value(data: mujoco.MjData) -> float:
        x = float(data.xpos[hand, 0])
        return x if x < 0.0 else 0.0

    return value


def metaworld_slow_hand(model: mujoco.MjModel) -> StyleValue:
    """``metaworld/slow_hand``: minus the linear speed of the Sawyer ``hand`` body frame, in m/s (0 at rest).

    A second Meta-World style, so that a two-style composition (flora.compose) exists in every suite: where
    ``metaworld/hand_x`` says *where* the hand should be, this says *how* it should move (gently), which the
    original task's reward does not ask for (the reference has only the hand-x style: docs/reference-notes.md,
    'Style rewards'). Read from the physics after the step as every style here:
    ``mj_objectVelocity`` of the body in the world frame (the velocity of the frame origin ``xpos``, equal to
    the translational Jacobian of the body times ``qvel``).
    """
    import numpy as np

    hand = _id(model, mujoco.mjtObj.mjOBJ_BODY, "hand", "metaworld/slow_hand")
    vel = np.zeros(6)

    def value(data: mujoco.MjData) -> float:
        # XBODY: the body frame at xpos, where hand_x reads the hand (BODY would be its centre of mass)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, hand, vel, 0)
        return -float(np.sqrt(vel[3] ** 2 + vel[4] ** 2 + vel[5] ** 2))

    return value


STYLES: dict[str, StyleBinder] = {
    "walker/height": walker_height,
    "walker/upright": walker_upright,
    "cheetah/head_height": cheetah_head_height,
    "cheetah/rootz": cheetah_rootz,
    "quadruped/torso_height": quadruped_torso_height,
    "metaworld/hand_x": metaworld_hand_x,
    "metaworld/slow_hand": metaworld_slow_hand,
}


def bind_styles(names: Sequence[str], model: mujoco.MjModel) -> tuple[tuple[str, StyleValue], ...]:
    """Resolve ``names`` against ``model`` once: ``((name, value(data) -> float), ...)`` in order.

    Raises:
      KeyError: a name is not in :data:`STYLES` (the message lists the known names).
    """
    out = []
    for name in names:
        if name not in STYLES:
            raise KeyError(f"unknown style {name!r}; known styles: {sorted(STYLES)}")
        out.append((name, STYLES[name](model)))
    return tuple(out)


def compute_styles(bound: Sequence[tuple[str, StyleValue]], data: mujoco.MjData) -> dict[str, float]:
    """Every bound style evaluated on ``data``: ``{name: float}`` (a fresh dict per call)."""
    return {name: value(data) for name, value in bound}


def style_values(names: Sequence[str], model: mujoco.MjModel, data: mujoco.MjData) -> Mapping[str, float]:
    """One-off convenience: bind ``names`` to ``model`` and evaluate on ``data`` (tests, tools)."""
    return compute_styles(bind_styles(names, model), data)
