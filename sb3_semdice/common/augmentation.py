"""
DrQ's random-shift augmentation of image observations (Kostrikov, Yarats & Fergus, 2021): each image is padded by
repeating its border pixels and cropped back to its size at a random offset, one offset per sample. It is kornia's
``RandomCrop`` with replicate padding, as DrQ's own code uses it; kornia is an optional dependency
(``pip install "sb3-semdice[pixels]"``).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import torch as th

PIXELS_EXTRA = 'pip install "sb3-semdice[pixels]"'


def require_kornia(argument: str) -> None:
    """
    :param argument: The argument that asked for the augmentation, which the message names.
    :raises ImportError: When kornia is not installed.
    """
    try:
        import kornia.augmentation  # noqa: F401
    except ImportError as error:
        raise ImportError(f"{argument} shifts images with kornia, which is not installed: {PIXELS_EXTRA}.") from error


@cache
def _random_crop(height: int, width: int, pad: int) -> Any:
    """kornia's random crop back to ``height`` x ``width`` after a replicate padding of ``pad`` pixels."""
    from kornia.augmentation import RandomCrop

    return RandomCrop((height, width), padding=pad, padding_mode="replicate", cropping_mode="slice")


def random_shift(images: th.Tensor, pad: int) -> th.Tensor:
    """
    Shift each image of a batch by up to ``pad`` pixels in each direction, independently per sample and alike across
    its channels (a frame stack moves as one), the border repeated where the shift uncovers it.

    :param images: Channel-first images, [B, C, H, W], of any dtype (uint8 images stay uint8).
    :param pad: The largest shift in pixels, >= 1.
    :return: The shifted images, of the same shape, dtype and device.
    """
    height, width = images.shape[-2:]
    # kornia works in floating point; a shift by whole pixels moves values without changing them.
    shifted = _random_crop(height, width, pad)(images.float())
    return shifted.to(images.dtype) if images.dtype.is_floating_point else shifted.round().to(images.dtype)
