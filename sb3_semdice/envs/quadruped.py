"""URLB's quadruped ``stand`` and ``jump`` tasks, built on dm-control's quadruped."""

from __future__ import annotations

from typing import Any

from dm_control.rl import control
from dm_control.suite import common, quadruped
from dm_control.utils import rewards

# Centre-of-mass height (metres) above which the jump term pays 1.
_JUMP_HEIGHT = 1.0


class Physics(quadruped.Physics):
    """dm-control's quadruped physics, plus the centre-of-mass height the jump task rewards."""

    def center_of_mass_height(self) -> float:
        """Height of the quadruped's centre of mass (the torso is the root of its body tree)."""
        return float(self.named.data.subtree_com["torso", "z"])


class Stand(quadruped.Move):
    """
    Stay upright: dm-control quadruped's upright reward alone. Inherits ``Move``'s random initial
    orientation and observations, so the observation space matches walk/run.

    :param random: seed or ``np.random.RandomState`` for the initial orientation
    """

    def __init__(self, random: Any = None) -> None:
        super().__init__(desired_speed=0, random=random)

    def get_reward(self, physics: Physics) -> float:
        return float(quadruped._upright_reward(physics))


class Jump(quadruped.Move):
    """
    Lift the centre of mass to ``_JUMP_HEIGHT`` while upright; the height term already pays 0.5 with the
    centre of mass on the floor, so being upright is rewarded from the start.

    :param random: seed or ``np.random.RandomState`` for the initial orientation
    """

    def __init__(self, random: Any = None) -> None:
        super().__init__(desired_speed=0, random=random)

    def get_reward(self, physics: Physics) -> float:
        jump_reward = rewards.tolerance(
            physics.center_of_mass_height(),
            bounds=(_JUMP_HEIGHT, float("inf")),
            margin=_JUMP_HEIGHT,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return float(quadruped._upright_reward(physics) * jump_reward)


def _environment(
    task: quadruped.Move,
    time_limit: float,
    environment_kwargs: dict[str, Any] | None,
) -> control.Environment:
    # The floor of dm-control's walk task (time limit x walk speed), as URLB uses for stand and jump.
    xml_string = quadruped.make_model(floor_size=quadruped._DEFAULT_TIME_LIMIT * quadruped._WALK_SPEED)
    physics = Physics.from_xml_string(xml_string, common.ASSETS)
    return control.Environment(
        physics,
        task,
        time_limit=time_limit,
        control_timestep=quadruped._CONTROL_TIMESTEP,
        **(environment_kwargs or {}),
    )


def stand(
    time_limit: float = quadruped._DEFAULT_TIME_LIMIT,
    random: Any = None,
    environment_kwargs: dict[str, Any] | None = None,
) -> control.Environment:
    """
    The quadruped stand environment.

    :param time_limit: episode length in seconds
    :param random: seed or ``np.random.RandomState`` of the task
    :param environment_kwargs: extra keyword arguments for ``control.Environment``
    :return: the dm-control environment
    """
    return _environment(Stand(random=random), time_limit, environment_kwargs)


def jump(
    time_limit: float = quadruped._DEFAULT_TIME_LIMIT,
    random: Any = None,
    environment_kwargs: dict[str, Any] | None = None,
) -> control.Environment:
    """
    The quadruped jump environment.

    :param time_limit: episode length in seconds
    :param random: seed or ``np.random.RandomState`` of the task
    :param environment_kwargs: extra keyword arguments for ``control.Environment``
    :return: the dm-control environment
    """
    return _environment(Jump(random=random), time_limit, environment_kwargs)
