"""RGRPPO: PPO for team-structured VecEnvs with the CPF-RGR prediction loss and intrinsic reward."""

from __future__ import annotations

import io
import pathlib
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import explained_variance, obs_as_tensor
from stable_baselines3.common.utils import set_random_seed as seed_everything
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from torch.nn import functional as F

from sb3_rgr import layout
from sb3_rgr.intrinsic import IntrinsicReward, prediction_loss, step_targets
from sb3_rgr.policies import EntityMLPPolicy, RGRPolicy, TeamPolicy
from sb3_rgr.rgr_ppo.buffers import TeamDictRolloutBuffer
from sb3_rgr.transfer import load_into

SelfRGRPPO = TypeVar("SelfRGRPPO", bound="RGRPPO")

# TRANSFER's 32 minibatches per epoch when batch_size is not given.
DEFAULT_MINIBATCHES = 32


def in_play(infos: list[dict]) -> np.ndarray | None:
    """Which rows are in play for their next action (``info["in_play"]``, True where absent), or ``None`` when no
    info says (every row of the team of a task is always in play)."""
    if not infos or "in_play" not in infos[0]:
        return None
    return np.fromiter((info.get("in_play", True) for info in infos), dtype=bool, count=len(infos))


def row_mean(values: th.Tensor, active: th.Tensor | None) -> th.Tensor:
    """The mean of per-row ``values`` over the rows in play (``active`` 1), the plain mean when ``active`` is
    ``None``."""
    if active is None:
        return values.mean()
    return (values * active).sum() / active.sum().clamp(min=1.0)


def row_mse(target: th.Tensor, prediction: th.Tensor, active: th.Tensor | None) -> th.Tensor:
    """The mean squared error over the rows in play (``F.mse_loss`` when ``active`` is ``None``)."""
    if active is None:
        return F.mse_loss(target, prediction)
    return row_mean((target - prediction) ** 2, active)


def normalized(advantages: th.Tensor, active: th.Tensor | None) -> th.Tensor:
    """Advantages normalised by their mean and standard deviation over the rows in play."""
    if active is None:
        return (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    mean = row_mean(advantages, active)
    std = row_mean((advantages - mean) ** 2, active).sqrt()
    return (advantages - mean) / (std + 1e-8) * active


def env_name(env: VecEnv) -> str | None:
    """The ``metadata["name"]`` of ``env`` or of the first VecEnv it wraps that has one (``None`` if none does)."""
    while env is not None:
        name = (getattr(env, "metadata", None) or {}).get("name")
        if name:
            return str(name)
        env = getattr(env, "venv", None)
    return None


def seed_vec_env(env: VecEnv, seed: int) -> None:
    """Seed a VecEnv, also one built on SuperSuit's ConcatVecEnv.

    SB3 VecEnvs store the seed for their next reset (``VecEnv.seed``). SuperSuit's stock SB3 wrapper
    forwards ``seed`` to its ``ConcatVecEnv``, which has none (``AttributeError``); that env is seeded
    through its own ``reset(seed=...)`` instead (copy ``i`` gets ``seed + i``), which takes its copies
    off their shared pickled RNG state; later unseeded resets continue those streams. A wrapper that
    defines its own ``seed`` over a gymnasium vector env is trusted to do this itself.
    """
    outer: Any = None
    inner: Any = env
    while isinstance(inner, VecEnvWrapper):
        outer, inner = inner, inner.venv
    if isinstance(inner, VecEnv) or (outer is not None and type(outer).seed is not VecEnvWrapper.seed):
        env.seed(seed)
    else:
        inner.reset(seed=seed)


class RGRPPO(PPO):
    """PPO with team-grouped minibatches, the auxiliary opponent-prediction loss and the intrinsic reward.

    A row whose info says ``in_play=False`` (an opponent removed while its game goes on, when the opponents learn:
    :class:`envs.NativeVecEnv`) is left out of the losses for its next step, and its return is cut where it left
    play, as at the end of an episode.

    The env must be a VecEnv whose rows are team-contiguous agents with :mod:`sb3_rgr.layout`
    observations (SuperSuit's PettingZoo conversion, or ``envs.make_vec_env``). The class defaults are the
    paper's (``vf_coef=0.5``, ``ent_coef=0.01``, ``n_steps=128``), with TRANSFER's code where the paper is
    silent (lr 1e-4, 4 epochs, 32 minibatches, GAE 0.95, clip 0.2, max grad norm 0.5); at a CPU budget they
    learn little. The tuned settings, the ones ``train.py`` uses, are :mod:`sb3_rgr.recipes`::

        recipe = recipes.get("predator-prey", "cpf-rgr", n_agents=5, n_opponents=2)
        model = RGRPPO(recipe.policy, envs.make_vec_env(recipe.task, **recipe.env_kwargs), **recipe.model_kwargs)
        model.learn(recipe.total_timesteps)

    :param policy: ``"RGRPolicy"`` (CPF-RGR / TRANSFER), ``"EntityMLPPolicy"`` (the MLP baseline) or a
        :class:`~sb3_rgr.policies.TeamPolicy` subclass
    :param env: the team VecEnv
    :param batch_size: minibatch size in agent rows, a multiple of the team size ``N``; ``None`` gives
        one 32nd of the rollout rounded down to whole teams
    :param pred_coef: weight of the auxiliary prediction loss (logged as ``train/pred_loss``)
    :param beta: weight of the intrinsic reward (logged as ``rollout/intrinsic_reward``), 0 disables it
    :param intrinsic_sign: -1 rewards accurate prediction, +1 rewards prediction error
    :param kwargs: see :class:`~stable_baselines3.ppo.PPO` for the other arguments

    ``gradient_reducer`` (an attribute, not saved; ``None`` by default) is called after every ``loss.backward()``,
    before the gradient clipping: data-parallel training sets it to a
    :class:`~sb3_rgr.rgr_ppo.data_parallel.GradientAverager`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "RGRPolicy": RGRPolicy,
        "MultiInputPolicy": RGRPolicy,
        "EntityMLPPolicy": EntityMLPPolicy,
    }
    policy: TeamPolicy
    rollout_buffer: TeamDictRolloutBuffer

    def __init__(
        self,
        policy: str | type[TeamPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        n_steps: int = 128,
        batch_size: int | None = None,
        n_epochs: int = 4,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.01,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        pred_coef: float = 1.0,
        beta: float = 0.01,
        intrinsic_sign: float = -1.0,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        self.pred_coef = pred_coef
        self.beta = beta
        self.intrinsic_sign = intrinsic_sign
        self.gradient_reducer: Callable[[], None] | None = None
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=self._default_batch_size(env, n_steps) if batch_size is None else batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            normalize_advantage=normalize_advantage,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            rollout_buffer_class=rollout_buffer_class or TeamDictRolloutBuffer,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            target_kl=target_kl,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _default_batch_size(env: GymEnv | str | None, n_steps: int) -> int:
        if not isinstance(env, VecEnv):
            # Placeholder for SB3's load(), which restores the saved batch_size afterwards.
            return 64
        n_agents = layout.team_size(env.observation_space)
        teams = env.num_envs * n_steps // n_agents
        # SB3's PPO refuses a minibatch of one row: one team of one agent.
        return max(max(teams // DEFAULT_MINIBATCHES, 1) * n_agents, 2)

    def _setup_model(self) -> None:
        self.n_agents, self.n_opponents = layout.check_space(self.observation_space)
        if self.n_envs % self.n_agents != 0:
            raise ValueError(f"the VecEnv has {self.n_envs} rows, not whole teams of N={self.n_agents}")
        if self.batch_size % self.n_agents != 0:
            raise ValueError(
                f"batch_size={self.batch_size} counts agent rows and must be a multiple of the team size "
                f"N={self.n_agents}"
            )
        self.intrinsic = IntrinsicReward(self.beta, self.intrinsic_sign)
        # Saved with the model, so that a bare model file says which env trained it (None: the env has no name;
        # a model loaded without an env keeps the name it was saved with).
        if self.env is not None:
            self.env_name = env_name(self.env)
        else:
            self.env_name = getattr(self, "env_name", None)
        super()._setup_model()
        # Saved with the model, so that load_for_env rebuilds the same input width on another team size.
        self.policy_kwargs = {**self.policy_kwargs, **self.policy.size_kwargs()}

    def _excluded_save_params(self) -> list[str]:
        # A reducer belongs to one process group of one run: never saved.
        return [*super()._excluded_save_params(), "gradient_reducer"]

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed python, numpy, torch, the action space and the env (see :func:`seed_vec_env`)."""
        if seed is None:
            return
        seed_everything(seed, using_cuda=self.device.type == th.device("cuda").type)
        self.action_space.seed(seed)
        if self.env is not None:
            seed_vec_env(self.env, seed)

    def _setup_learn(self, total_timesteps, callback=None, reset_num_timesteps=True, tb_log_name="run",
                     progress_bar=False):
        fresh = reset_num_timesteps or self._last_obs is None
        out = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if fresh or not hasattr(self, "_last_in_play"):
            # A reset env: every row starts in play.
            self._last_in_play: np.ndarray | None = None
        return out

    def _bootstrap_timeouts(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]) -> None:
        """Add ``gamma * V(terminal obs)`` to the rows cut by the time limit, evaluating whole teams."""
        rows = np.array(
            [
                i
                for i in np.flatnonzero(dones)
                if infos[i].get("terminal_observation") is not None and infos[i].get("TimeLimit.truncated", False)
            ],
            dtype=np.int64,
        )
        if len(rows) == 0:
            return
        team_rows = (np.unique(rows // self.n_agents)[:, None] * self.n_agents + np.arange(self.n_agents)).ravel()
        if any(infos[i].get("terminal_observation") is None for i in team_rows):
            raise RuntimeError("a team ended with some members lacking terminal_observation; teams must end together")
        terminal = {
            key: np.stack([infos[i]["terminal_observation"][key] for i in team_rows])
            for key in self.observation_space.spaces  # type: ignore[union-attr]
        }
        with th.no_grad():
            values = self.policy.predict_values(obs_as_tensor(terminal, self.device)).cpu().numpy().ravel()
        rewards[rows] += self.gamma * values[np.searchsorted(team_rows, rows)]

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's rollout loop with one forward pass per step that also gives the opponent predictions,
        the intrinsic reward, the prediction targets and a team-wise timeout bootstrap."""
        assert self._last_obs is not None, "No previous observation was provided"
        assert isinstance(rollout_buffer, TeamDictRolloutBuffer), "RGRPPO needs its TeamDictRolloutBuffer"
        self.policy.set_training_mode(False)

        n_steps = 0
        rollout_buffer.reset()
        intrinsic_rewards = []
        callback.on_rollout_start()

        while n_steps < n_rollout_steps:
            # inference_mode: the outputs only go to numpy, and it spares the per-op autograd bookkeeping
            with th.inference_mode():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                actions, values, log_probs, predictions = self.policy.forward_with_predictions(obs_tensor)
            actions = actions.cpu().numpy()

            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high)

            new_obs, rewards, dones, infos = env.step(clipped_actions)

            self.num_timesteps += env.num_envs

            callback.update_locals(locals())
            if not callback.on_step():
                return False

            self._update_info_buffer(infos, dones)
            n_steps += 1

            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)

            rewards = np.asarray(rewards, dtype=np.float32).copy()
            targets = mask = None
            if predictions is not None:
                targets, mask = step_targets(self._last_obs, new_obs, dones, infos)  # type: ignore[arg-type]
                if self.beta != 0:
                    rewards, r_in = self.intrinsic(rewards, predictions, targets, mask)
                    intrinsic_rewards.append(r_in.mean())

            self._bootstrap_timeouts(rewards, dones, infos)

            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
                pred_targets=targets,
                pred_mask=mask,
                active=self._last_in_play,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_in_play = in_play(infos)
            # A row that left play ends its return there, as an episode's end would.
            self._last_episode_starts = dones if self._last_in_play is None else dones | ~self._last_in_play

        with th.no_grad():
            values = self.policy.predict_values(obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]

        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=self._last_episode_starts)
        if intrinsic_rewards:
            self.logger.record("rollout/intrinsic_reward", float(np.mean(intrinsic_rewards)))

        callback.update_locals(locals())

        callback.on_rollout_end()

        return True

    def train(self) -> None:
        """
        Update policy using the currently gathered rollout buffer.
        """
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update optimizer learning rate
        self._update_learning_rate(self.policy.optimizer)
        # Compute current clip range
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        # Optional: clip range for the value function
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]

        entropy_losses = []
        pg_losses, value_losses, pred_losses = [], [], []
        clip_fractions = []

        continue_training = True
        # train for n_epochs epochs
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            # Do a complete pass on the rollout buffer
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    # Convert discrete action from float to long
                    actions = rollout_data.actions.long().flatten()

                values, log_prob, entropy, predictions = self.policy.evaluate_actions_with_predictions(
                    rollout_data.observations, actions
                )
                values = values.flatten()
                # Normalize advantage
                advantages = rollout_data.advantages
                # Normalization does not make sense if mini batchsize == 1, see GH issue #325
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = normalized(advantages, rollout_data.active)

                # ratio between old and new policy, should be one at the first iteration
                ratio = th.exp(log_prob - rollout_data.old_log_prob)

                # clipped surrogate loss
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -row_mean(th.min(policy_loss_1, policy_loss_2), rollout_data.active)

                # Logging
                pg_losses.append(policy_loss.item())
                clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float()).item()
                clip_fractions.append(clip_fraction)

                if self.clip_range_vf is None:
                    # No clipping
                    values_pred = values
                else:
                    # Clip the difference between old and new value
                    # NOTE: this depends on the reward scaling
                    values_pred = rollout_data.old_values + th.clamp(
                        values - rollout_data.old_values, -clip_range_vf, clip_range_vf
                    )
                # Value loss using the TD(gae_lambda) target
                value_loss = row_mse(rollout_data.returns, values_pred, rollout_data.active)
                value_losses.append(value_loss.item())

                # Entropy loss favor exploration
                if entropy is None:
                    # Approximate entropy when no analytical form
                    entropy_loss = -th.mean(-log_prob)
                else:
                    entropy_loss = -row_mean(entropy, rollout_data.active)

                entropy_losses.append(entropy_loss.item())

                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss

                # Auxiliary opponent-prediction loss (absent for TRANSFER); a zero weight leaves PPO's graph as is
                if predictions is not None:
                    pred_loss = prediction_loss(predictions, rollout_data.pred_targets, rollout_data.pred_mask)
                    pred_losses.append(pred_loss.item())
                    if self.pred_coef != 0:
                        loss = loss + self.pred_coef * pred_loss

                # Calculate approximate form of reverse KL Divergence for early stopping
                # see issue #417: https://github.com/DLR-RM/stable-baselines3/issues/417
                # and discussion in PR #419: https://github.com/DLR-RM/stable-baselines3/pull/419
                # and Schulman blog: http://joschu.net/blog/kl-approx.html
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)

                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                # Optimization step
                self.policy.optimizer.zero_grad()
                loss.backward()
                if self.gradient_reducer is not None:  # data-parallel ranks average their gradients here
                    self.gradient_reducer()
                # Clip grad norm
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()

            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())

        # Logs
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        if pred_losses:
            self.logger.record("train/pred_loss", np.mean(pred_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if self.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    @classmethod
    def load_for_env(
        cls: type[SelfRGRPPO],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: VecEnv,
        **kwargs: Any,
    ) -> SelfRGRPPO:
        """Build a model for ``env`` (any team size) with the policy class and policy kwargs saved in
        ``path``, and load the saved parameters into it (see :func:`sb3_rgr.transfer.load_into`).

        The algorithm's hyperparameters are *not* read from the file: pass them in ``kwargs``.

        :param path: a zip saved by ``model.save``
        :param env: the new team VecEnv
        :param kwargs: RGRPPO arguments (``policy_kwargs``, if given, must equal the saved ones)
        """
        data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
        if data is None:
            raise ValueError(f"no model data in {path}")
        policy_kwargs = dict(data.get("policy_kwargs", {}))
        policy_kwargs.pop("device", None)
        if "policy_kwargs" in kwargs and kwargs.pop("policy_kwargs") != policy_kwargs:
            raise ValueError(f"the given policy_kwargs differ from the saved ones: {policy_kwargs}")
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
        model = cls(data["policy_class"], env, policy_kwargs=policy_kwargs, **kwargs)
        load_into(model, path)
        return model
