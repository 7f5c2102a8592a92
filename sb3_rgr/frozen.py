"""A saved team policy that plays one side of a game inside the env: observations in, moves out, no learning.

``envs.make_vec_env(task, n_envs, learner="prey", opponent_policy=FrozenPolicy("predators.zip"))`` trains prey
against saved predators with an ordinary VecEnv: the frozen side acts inside the env's step, batched over every
game, and the learner never sees it.
"""

from __future__ import annotations

import io
import pathlib

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_rgr import layout
from sb3_rgr.policies import TeamPolicy
from sb3_rgr.transfer import load_policy_state


class FrozenPolicy:
    """The policy saved in an ``RGRPPO`` model zip, as a callable from a batch of layout observations to moves.

    Size-agnostic like :meth:`~sb3_rgr.rgr_ppo.RGRPPO.load_for_env`: the first batch of each team size builds a
    policy for its observation space with the saved policy kwargs and loads the saved parameters into it.

    :param path: a model zip saved by ``RGRPPO`` (CPF-RGR, TRANSFER or the MLP)
    :param deterministic: play the most likely move (default) or sample one (from torch's global generator)
    :param device: torch device of the forward pass
    """

    def __init__(self, path: str | pathlib.Path | io.BufferedIOBase, deterministic: bool = True,
                 device: th.device | str = "cpu") -> None:
        data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
        if data is None or "policy_class" not in data:
            raise ValueError(f"{path} holds no saved model")
        if not (isinstance(data["policy_class"], type) and issubclass(data["policy_class"], TeamPolicy)):
            raise ValueError(f"{path} holds a {getattr(data['policy_class'], '__name__', data['policy_class'])}, "
                             "not a team policy of sb3_rgr")
        self.path = path
        self.env_name: str | None = data.get("env_name")
        """The versioned name of the env it was trained on (it names the task and the side), if it was saved."""
        self.deterministic = deterministic
        self.device = th.device(device)
        self._policy_class: type[TeamPolicy] = data["policy_class"]
        self._action_space: spaces.Space = data.get("action_space", spaces.Discrete(5))
        self._policy_kwargs = {k: v for k, v in data.get("policy_kwargs", {}).items() if k != "device"}
        self._policies: dict[tuple[int, ...], TeamPolicy] = {}

    def policy_for(self, observation_space: spaces.Dict) -> TeamPolicy:
        """The saved policy built for ``observation_space`` (one per team size, kept)."""
        n_agents, n_opponents = layout.check_space(observation_space)
        key = (n_agents, n_opponents, *(observation_space[k].shape[-1] for k in (layout.SELF, layout.OPPONENTS)))
        if key not in self._policies:
            policy = self._policy_class(observation_space, self._action_space, lambda _: 0.0, **self._policy_kwargs)
            policy = policy.to(self.device)
            if isinstance(self.path, io.BufferedIOBase):
                self.path.seek(0)
            load_policy_state(policy, self.path, device=self.device)
            policy.set_training_mode(False)
            self._policies[key] = policy
        return self._policies[key]

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Moves ``(B,)`` for a batch of observations ``(B, ...)`` of whole teams (rows team-contiguous)."""
        if layout.ALLIES_ID in obs:
            raise ValueError("a frozen side plays observations of every entity; these hold the nearest ones only "
                             f"({layout.ID_KEYS}), whose team size their arrays do not show")
        n_agents = obs[layout.ALLIES].shape[1] + 1
        space = layout.make_space(n_agents, obs[layout.OPPONENTS].shape[1], self_dim=obs[layout.SELF].shape[1],
                                  entity_dim=obs[layout.OPPONENTS].shape[2])
        actions, _ = self.policy_for(space).predict(obs, deterministic=self.deterministic)
        return np.asarray(actions, dtype=np.int64).reshape(-1)
