"""rl_zoo3's ExperimentManager, with SEMDICE measured by state entropy and SAC/TD3 started from a SEMDICE model."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import Any

import optuna
import rl_zoo3.exp_manager
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_semdice.common.validation import is_int
from sb3_semdice.evaluation import EntropyEvalCallback
from sb3_semdice.finetune.cli import EXPANSION_HAND_OFF, expansion_problems
from sb3_semdice.finetune.handoff import init_from_semdice, make_finetune_model
from sb3_semdice.finetune.pretrained import ALGOS as FINETUNE_ALGOS
from sb3_semdice.finetune.pretrained import check_pretrained
from sb3_semdice.finetune.prior_data import prior_replay_buffer
from sb3_semdice.finetune.settings import PriorData, WarmStart
from sb3_semdice.finetune.warm_start import warm_start_class
from sb3_semdice.semdice import SEMDICE
from sb3_semdice.zoo.callbacks import EntropyTrialEvalCallback, entropy_scale, single_env, states_per_evaluation
from sb3_semdice.zoo.hyperparams_opt import MAX_BATCH_SIZE
from sb3_semdice.zoo.registration import ALGO


@contextmanager
def _entropy_trial_evaluation() -> Iterator[None]:
    """Have rl_zoo3's ``objective`` build :class:`EntropyTrialEvalCallback` where it builds ``TrialEvalCallback``."""
    original = rl_zoo3.exp_manager.TrialEvalCallback
    rl_zoo3.exp_manager.TrialEvalCallback = EntropyTrialEvalCallback  # type: ignore[misc]
    try:
        yield
    finally:
        rl_zoo3.exp_manager.TrialEvalCallback = original  # type: ignore[misc]


@contextmanager
def _closed_storage(url: str | None) -> Iterator[None]:
    """
    Have rl_zoo3's study use a database storage made here from its ``--storage`` URL, and close its connections
    (dispose of its SQLAlchemy engine) when the block ends: rl_zoo3 hands optuna the URL, whose storage keeps a pool of
    connections open as long as the process runs. A journal file (``.log``) or no storage is left to rl_zoo3.
    """
    if url is None or url.endswith(".log"):
        yield
        return
    storage = optuna.storages.RDBStorage(url)
    create_study = optuna.create_study

    def create_study_on_storage(*args: Any, **kwargs: Any) -> optuna.Study:
        return create_study(*args, **{**kwargs, "storage": storage})

    optuna.create_study = create_study_on_storage
    try:
        yield
    finally:
        optuna.create_study = create_study
        storage.engine.dispose()


class SEMDICEExperimentManager(ExperimentManager):
    """
    rl_zoo3's experiment manager with two changes, and none for other algorithms otherwise
    (but that a ``--storage`` database's connections are closed when tuning ends):

    * SEMDICE is evaluated by the state entropy of its policy, never by reward: ``--eval-freq``
      runs :class:`~sb3_semdice.evaluation.EntropyEvalCallback` (``eval/state_entropy``, with
      ``--eval-episodes`` episodes' worth of states), and ``-optimize`` maximises the state entropy
      (:class:`~sb3_semdice.zoo.callbacks.EntropyTrialEvalCallback`), with optuna pruning as usual.
    * ``pretrained``: the SAC/TD3/DDPG model rl_zoo3 creates is initialised from a SEMDICE zip with
      :func:`~sb3_semdice.finetune.init_from_semdice` before training, and by default warm-started: it is
      then the algorithm's :func:`~sb3_semdice.finetune.warm_start_class`, whose zip the algorithm loads.
      With ``expansion``, SAC fine-tunes by policy expansion instead: the model is the
      :class:`~sb3_semdice.finetune.ExpansionSAC` of :func:`~sb3_semdice.finetune.make_finetune_model`, whose zip
      ``ExpansionSAC.load`` loads.

    :param args: rl_zoo3's positional arguments (see ``rl_zoo3.exp_manager.ExperimentManager``)
    :param pretrained: path of a SEMDICE zip to initialise the model from, or ``None``
    :param copy_critic: also initialise the Q networks' hidden layers from SEMDICE's
    :param warm_start: with ``pretrained``: ``True`` for :class:`~sb3_semdice.finetune.WarmStart`'s defaults
        (none with ``expansion``), a ``WarmStart``, or ``False`` / ``None`` for the plain hand-off
    :param expansion: with ``pretrained`` and SAC: policy expansion, with its defaults, instead of the warm start
    :param prior_buffer: with ``pretrained``: the pre-training's replay buffer file, relabelled for the env's task and
        mixed into every batch (:func:`~sb3_semdice.finetune.make_finetune_model`'s data hand-off)
    :param prior_data: how the prior data is used (:class:`~sb3_semdice.finetune.PriorData`; ``None``: its defaults)
    :param copy_actor: with ``pretrained``: start from the pre-trained actor (``False``: the model's fresh one, with
        the data hand-off and ``warm_start=False``)
    :param kwargs: rl_zoo3's keyword arguments
    """

    def __init__(
        self,
        *args: Any,
        pretrained: str | None = None,
        copy_critic: bool = False,
        warm_start: WarmStart | bool | None = True,
        expansion: bool = False,
        prior_buffer: str | None = None,
        prior_data: PriorData | None = None,
        copy_actor: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if prior_buffer is not None and pretrained is None:
            raise ValueError("The data hand-off comes with the pre-trained model: pass pretrained=<zip> too.")
        self.prior_buffer = prior_buffer
        self.prior_data = prior_data
        self.copy_actor = copy_actor
        if expansion and pretrained is None:
            raise ValueError("Policy expansion needs the pre-trained model: pass pretrained=<SEMDICE zip>.")
        self.pretrained = pretrained
        self.copy_critic = copy_critic
        self.expansion = expansion
        if pretrained is None or not warm_start:
            self.warm_start = None
        elif warm_start is True:
            self.warm_start = None if expansion else WarmStart()
        else:
            self.warm_start = warm_start
        if pretrained is not None:
            self._check_pretrained(pretrained)
        # Recorded in args.yml next to rl_zoo3's own arguments.
        self.args.pretrained = pretrained
        self.args.copy_critic = copy_critic
        self.args.warm_start = None if self.warm_start is None else asdict(self.warm_start)
        self.args.expansion = expansion
        self.args.prior_buffer = prior_buffer
        self.args.prior_data = None if prior_data is None else asdict(prior_data)
        self.args.copy_actor = copy_actor

    def _check_pretrained(self, pretrained: str) -> None:
        problems = []
        if self.algo not in FINETUNE_ALGOS:
            problems.append(f"--pretrained initialises one of {', '.join(FINETUNE_ALGOS)}, not --algo {self.algo}.")
        if self.optimize_hyperparameters:
            problems.append(
                "--pretrained does not apply to -optimize: tune from scratch, or fine-tune with fixed settings."
            )
        if self.continue_training:
            problems.append("--pretrained and -i/--trained-agent both give the initial weights: pass one of them.")
        try:
            check_pretrained(pretrained)
        except (FileNotFoundError, ValueError) as error:
            problems.append(f"--pretrained {pretrained}: {error}")
        if self.warm_start is not None and not isinstance(self.warm_start, WarmStart):
            problems.append(f"warm_start must be a WarmStart, True or False, not {self.warm_start!r}.")
        if self.expansion:
            problems += expansion_problems(self.algo, self.copy_critic)
            if self.warm_start is not None:
                problems.append("Policy expansion replaces the warm start: pass warm_start=True or False with it.")
            if self.prior_buffer is not None:
                problems.append("Policy expansion does not take prior data yet: drop --prior-buffer or --expansion.")
        if not self.copy_actor and self.warm_start is not None:
            problems.append("A fresh actor leaves the warm start nothing to keep: add --no-warm-start.")
        if problems:
            raise ValueError("\n".join(problems))

    @contextmanager
    def _finetune_algorithm(self, pretrained: str) -> Iterator[None]:
        """
        Have rl_zoo3 build the fine-tuned model: policy expansion's :class:`~sb3_semdice.finetune.ExpansionSAC`, or
        the algorithm's warm-start class, given the pre-trained model and the warm start.

        :param pretrained: the SEMDICE zip
        """
        algos = rl_zoo3.exp_manager.ALGOS
        original = algos[self.algo]
        # rl_zoo3's table holds classes; it only calls them. _check_pretrained made this algorithm SAC, TD3 or DDPG
        # (SAC with expansion).
        build: Callable[..., BaseAlgorithm]
        if self.expansion:
            # As python -m sb3_semdice.finetune --expansion builds it; rl_zoo3's settings override the architecture
            # that it reads from SEMDICE, and the prior's copy refuses one that differs.
            build = functools.partial(
                make_finetune_model, self.algo, pretrained=pretrained, warm_start=None, expansion=True
            )
        else:
            data: dict[str, Any] = {}
            if self.prior_buffer is not None:
                relabelled = prior_replay_buffer(self.prior_buffer, self.env_name.gym_id, progress_bar=True)
                data = {"prior_buffer": relabelled, "prior_data": self.prior_data}
            build = functools.partial(
                warm_start_class(original),  # type: ignore[arg-type]
                pretrained=pretrained,
                warm_start=self.warm_start,
                **data,
            )
        algos[self.algo] = build  # type: ignore[assignment]
        try:
            yield
        finally:
            algos[self.algo] = original

    def setup_experiment(self) -> tuple[BaseAlgorithm, dict[str, Any]] | None:
        if self.pretrained is None or (self.warm_start is None and not self.expansion and self.prior_buffer is None):
            results = super().setup_experiment()
        else:
            with self._finetune_algorithm(self.pretrained):
                results = super().setup_experiment()
        if self.algo == ALGO and self.optimize_hyperparameters:
            self._check_buffer_holds_the_batches()
        if results is not None and self.pretrained is not None:
            model, _ = results
            if self.expansion:
                # make_finetune_model made the pre-trained actor the model's prior.
                print(f"Hand-off from {self.pretrained}: {EXPANSION_HAND_OFF}")
            elif self.copy_actor:
                init_from_semdice(model, self.pretrained, copy_critic=self.copy_critic)  # type: ignore[arg-type]
                print(f"Initialised the {self.algo.upper()} actor from {self.pretrained}")
                print(f"Warm start: {self.warm_start if self.warm_start is not None else 'off (plain hand-off)'}")
        return results

    def _check_buffer_holds_the_batches(self) -> None:
        """
        Refuse to tune with a replay buffer smaller than the largest batch the sampler draws: those trials would
        train on duplicated samples, which the k-NN masks out, so their batch_size would not be the one they report.
        """
        default = inspect.signature(SEMDICE).parameters["buffer_size"].default
        buffer_size = self._hyperparams.get("buffer_size", default)
        # A buffer_size of another type is SEMDICE's to refuse, naming it.
        if is_int(buffer_size) and buffer_size < MAX_BATCH_SIZE:
            raise ValueError(
                f"-optimize samples batch_size up to {MAX_BATCH_SIZE}, more than buffer_size={buffer_size}: pass "
                f"--hyperparams buffer_size:{MAX_BATCH_SIZE} (or more)."
            )

    def create_callbacks(self) -> None:
        if self.algo != ALGO:
            super().create_callbacks()
            return
        # rl_zoo3's reward EvalCallback is replaced by the entropy evaluation.
        eval_freq, self.eval_freq = self.eval_freq, -1
        super().create_callbacks()
        self.eval_freq = eval_freq
        if self.eval_freq > 0 and not self.optimize_hyperparameters:
            env = single_env(self.create_envs(1, eval_env=True))
            self.callbacks.append(
                EntropyEvalCallback(
                    env,
                    # Counted in env steps of all the training envs, as --eval-freq is.
                    eval_freq=self.eval_freq,
                    n_states=states_per_evaluation(env, self.n_eval_episodes),
                    scale=entropy_scale(env),
                    # Where rl_zoo3's EvalCallback keeps them, for enjoy --load-best.
                    best_model_save_path=self.save_path,
                    log_path=self.save_path,
                    verbose=self.verbose,
                )
            )

    def hyperparameters_optimization(self) -> None:
        with _closed_storage(self.storage):
            if self.algo != ALGO:
                super().hyperparameters_optimization()
                return
            # Around the whole study, so that the trials of --n-jobs threads all see the swap.
            with _entropy_trial_evaluation():
                super().hyperparameters_optimization()
