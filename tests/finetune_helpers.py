"""What the fine-tuning tests share: tiny settings, and a SEMDICE model trained a little to fine-tune from."""

from pathlib import Path

from sb3_semdice import SEMDICE

ROOT = Path(__file__).resolve().parents[1]
SMALL_ARCH = [32, 32]
FAST = {"learning_starts": 50, "batch_size": 32}


def small(**extra) -> dict:
    """Fresh policy kwargs each time: SB3 writes into the dict it is given (``use_sde`` for SAC)."""
    return {"net_arch": SMALL_ARCH, **extra}


def pretrained_semdice() -> SEMDICE:
    """A SEMDICE model on Pendulum-v1, trained a little, so that its networks are no longer at their initialisation."""
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(state_net_arch=[32]), seed=0, **FAST)
    return model.learn(200)
