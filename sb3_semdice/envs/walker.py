"""URLB's walker ``flip`` task, built on dm-control's planar walker."""

from __future__ import annotations

from typing import Any

from dm_control.rl import control
from dm_control.suite import walker
from dm_control.utils import rewards

# Angular momentum of the walker about the y axis above which the spin term pays 1.
_SPIN_SPEED = 5.0


class Physics(walker.Physics):
    """dm-control's walker physics, plus the angular momentum the flip task rewards."""

    def torso_angular_momentum(self) -> float:
        """
        Angular momentum about the world y axis (the walker's rotation axis) of the body tree rooted at
        the torso, i.e. of the whole walker, about its centre of mass.

        MuJoCo fills ``subtree_angmom`` only when a subtree-velocity quantity is needed; the walker model's
        ``torso_subtreelinvel`` sensor ensures it is computed by every ``forward``/``step``.
        """
        return float(self.named.data.subtree_angmom["torso"][1])


class Flip(walker.PlanarWalker):
    """
    Spin forward about the y axis while staying up: the stand reward of dm-control's walker tasks,
    scaled by how close the angular momentum is to ``_SPIN_SPEED``, the way walk/run scale it by speed.

    :param random: seed or ``np.random.RandomState`` for the initial joint configuration
    """

    def __init__(self, random: Any = None) -> None:
        # move_speed=0 makes the parent's reward the pure stand reward, reused below.
        super().__init__(move_speed=0, random=random)

    def get_reward(self, physics: Physics) -> float:
        stand_reward = super().get_reward(physics)
        spin_reward = rewards.tolerance(
            physics.torso_angular_momentum(),
            bounds=(_SPIN_SPEED, float("inf")),
            margin=_SPIN_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
        return float(stand_reward * (5 * spin_reward + 1) / 6)


def flip(
    time_limit: float = walker._DEFAULT_TIME_LIMIT,
    random: Any = None,
    environment_kwargs: dict[str, Any] | None = None,
) -> control.Environment:
    """
    The walker flip environment, with the time limit and control step of dm-control's walker tasks.

    :param time_limit: episode length in seconds
    :param random: seed or ``np.random.RandomState`` of the task
    :param environment_kwargs: extra keyword arguments for ``control.Environment``
    :return: the dm-control environment
    """
    physics = Physics.from_xml_string(*walker.get_model_and_assets())
    return control.Environment(
        physics,
        Flip(random=random),
        time_limit=time_limit,
        control_timestep=walker._CONTROL_TIMESTEP,
        **(environment_kwargs or {}),
    )
