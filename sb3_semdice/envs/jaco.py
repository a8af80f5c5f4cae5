"""URLB's four jaco ``reach_*`` tasks: dm-control manipulation's reach task with a fixed target site."""

from __future__ import annotations

import numpy as np
from dm_control import composer
from dm_control.manipulation import reach
from dm_control.manipulation.shared import arenas, constants, observations, robots, workspaces

# Seen from above the table: "top" is +y, "left" is -x. The target lies on the table surface.
_TARGET_OFFSET = 0.09
_TARGET_HEIGHT = 0.001
TARGETS: dict[str, tuple[float, float, float]] = {
    "reach_top_left": (-_TARGET_OFFSET, _TARGET_OFFSET, _TARGET_HEIGHT),
    "reach_top_right": (_TARGET_OFFSET, _TARGET_OFFSET, _TARGET_HEIGHT),
    "reach_bottom_left": (-_TARGET_OFFSET, -_TARGET_OFFSET, _TARGET_HEIGHT),
    "reach_bottom_right": (_TARGET_OFFSET, -_TARGET_OFFSET, _TARGET_HEIGHT),
}
TIME_LIMIT = 10.0


class FixedTargetReach(reach.Reach):
    """
    dm-control's Jaco arm + hand reach task with the target site at one fixed position. The reward is the
    parent's: ``tolerance(|tool-centre point - target|, bounds=(0, 0.05), margin=0.05)``.

    The tool-centre point starts in the spawn box of dm-control's table-top (Duplo) reach task, above the
    table the target lies on.

    :param target_position: world position of the target site
    :param obs_settings: which observables to enable (state features by default: no cameras)
    :param control_timestep: seconds between agent actions
    """

    def __init__(
        self,
        target_position: tuple[float, float, float],
        obs_settings: observations.ObservationSettings = observations.PERFECT_FEATURES,
        control_timestep: float = constants.CONTROL_TIMESTEP,
    ) -> None:
        # A degenerate target box makes the parent's target placer always return the fixed position.
        target_box = workspaces.BoundingBox(lower=target_position, upper=target_position)
        workspace = reach._ReachWorkspace(
            target_bbox=target_box,
            tcp_bbox=reach._DUPLO_WORKSPACE.tcp_bbox,
            arm_offset=robots.ARM_OFFSET,
        )
        super().__init__(
            arena=arenas.Standard(),
            arm=robots.make_arm(obs_settings=obs_settings),
            hand=robots.make_hand(obs_settings=obs_settings),
            prop=None,
            obs_settings=obs_settings,
            workspace=workspace,
            control_timestep=control_timestep,
        )
        self._target_position = np.asarray(target_position, dtype=np.float64)

    @property
    def target_position(self) -> np.ndarray:
        """World position of the target site."""
        return self._target_position.copy()


def load(
    task: str,
    time_limit: float = TIME_LIMIT,
    random_state: int | np.random.RandomState | None = None,
) -> composer.Environment:
    """
    A jaco reach environment.

    :param task: one of ``TARGETS`` (``reach_top_left``, ...)
    :param time_limit: episode length in seconds
    :param random_state: seed or ``np.random.RandomState`` of the environment
    :return: the composer environment, with observations stripped of their singleton buffer dimension
    """
    return composer.Environment(
        FixedTargetReach(TARGETS[task]),
        time_limit=time_limit,
        random_state=random_state,
        strip_singleton_obs_buffer_dim=True,
    )
