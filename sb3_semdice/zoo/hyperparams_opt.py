"""SEMDICE's search space for rl_zoo3's ``-optimize``, in the shape of ``rl_zoo3.hyperparams_opt``."""

from __future__ import annotations

from typing import Any

import optuna

# Hidden width of the actor, the Q head(s) and the nu/mu state networks (two layers each).
NET_WIDTHS = (64, 128, 256, 512)
ENT_COEFS = ("auto", "0.001", "0.01", "0.1")
# Batch sizes are drawn as 2**6 = 64 to 2**10 = 1024 (the paper's size): always above the largest knn_k.
BATCH_SIZE_POWS = (6, 10)
MAX_BATCH_SIZE = 2 ** BATCH_SIZE_POWS[1]


def sample_semdice_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample SEMDICE hyperparameters (rl_zoo3's sampler signature).

    Sampled: learning rate, batch size (which is also the particle set of the k-NN density),
    discount, env steps per update (``train_freq``; ``gradient_steps`` stays as configured),
    the f-divergence and its weight ``alpha``, ``knn_k``, ``knn_standardize``, the entropy bonus and
    the network width.
    ``policy_kwargs`` is replaced as a whole, as rl_zoo3's own samplers do.

    :param trial: the optuna trial
    :param n_actions: size of the action space (unused)
    :param n_envs: number of parallel environments (unused)
    :param additional_args: rl_zoo3's extra arguments (unused: SEMDICE has no HER variant)
    :return: keyword arguments of ``SEMDICE``
    """
    one_minus_gamma = trial.suggest_float("one_minus_gamma", 1e-3, 0.05, log=True)
    batch_size_pow = trial.suggest_int("batch_size_pow", *BATCH_SIZE_POWS)
    trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True)
    trial.suggest_int("train_freq", 1, 4)
    trial.suggest_float("alpha", 0.05, 5.0, log=True)
    trial.suggest_categorical("f_divergence", ["soft_chisq", "chisq", "kl"])
    trial.suggest_int("knn_k", 3, 12)
    trial.suggest_categorical("knn_standardize", [False, True])
    trial.suggest_categorical("ent_coef", list(ENT_COEFS))
    trial.suggest_categorical("net_width", list(NET_WIDTHS))

    trial.set_user_attr("gamma", 1 - one_minus_gamma)
    trial.set_user_attr("batch_size", 2**batch_size_pow)
    return convert_semdice_params(trial.params)


def convert_semdice_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn the values :func:`sample_semdice_params` draws into SEMDICE's arguments; rl_zoo3 also
    calls it when ``--trial-id`` loads a trial from a study.

    :param sampled_params: a trial's ``params`` (rl_zoo3's converter signature)
    :return: keyword arguments of ``SEMDICE``
    """
    width = sampled_params["net_width"]
    ent_coef = sampled_params["ent_coef"]
    return {
        "learning_rate": sampled_params["learning_rate"],
        "batch_size": 2 ** sampled_params["batch_size_pow"],
        "gamma": 1 - sampled_params["one_minus_gamma"],
        "train_freq": sampled_params["train_freq"],
        "alpha": sampled_params["alpha"],
        "f_divergence": sampled_params["f_divergence"],
        "knn_k": sampled_params["knn_k"],
        # Studies from before the knob existed searched without it.
        "knn_standardize": sampled_params.get("knn_standardize", False),
        "ent_coef": ent_coef if ent_coef.startswith("auto") else float(ent_coef),
        "policy_kwargs": {"net_arch": [width, width], "state_net_arch": [width, width]},
    }
