"""The exceptions of the package that SB3's callers catch by SB3's own classes."""

from __future__ import annotations


class InvalidParametersError(ValueError, RuntimeError):
    """
    Parameters that do not fit a model: a missing or unexpected module or key, a wrong shape, NaN or inf. It is a
    ``RuntimeError``, which torch's ``load_state_dict`` raises and SB3's callers (its ``load``, its tests) catch, and
    a ``ValueError``, which SB3's ``set_parameters`` raises for a missing module: code written for either catches it.
    """


class SpaceMismatchError(ValueError):
    """
    Two things that must share their observation and action spaces (a model, an environment, a replay buffer) do not.
    A ``ValueError``, as SB3's ``check_for_correct_spaces`` raises.
    """
