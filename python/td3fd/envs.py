"""Gymnasium environments over the native simulator (``td3fd._native``)."""

from typing import Any, Optional

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native


def _spaces():
    observation = spaces.Dict(
        {
            # Row-major depth image: 255 = at the camera, 0 = at its 20 m limit or beyond (or a hole).
            "depth": spaces.Box(0, 255, (_native.DEPTH_HEIGHT, _native.DEPTH_WIDTH), np.uint8),
            # Normalised state: goal direction and distance, altitude, velocity, yaw rate.
            "state": spaces.Box(-np.inf, np.inf, (_native.STATE_DIM,), np.float32),
        }
    )
    # Forward speed, climb rate, yaw rate, each in [-1, 1].
    action = spaces.Box(-1.0, 1.0, (_native.ACTION_DIM,), np.float32)
    return observation, action


def _json(randomisation: Optional[dict]) -> Optional[str]:
    import json

    return None if randomisation is None else json.dumps(randomisation)


def _seed_from(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1))


class Td3fdEnv(gymnasium.Env):
    """One UAV with a depth camera flying to a goal through a world's obstacles.

    ``world``: a built-in world (``world1``, ``world2``, ``rocks``, ``neighborhood``, ``forest``,
    ``walls``, ``poles``, generated from ``world_seed``) or ``scene``: a scene file (TOML or JSON, ``td3fd export-scene``).
    ``terminated`` is a success or a crash, ``truncated`` the step limit (``max_steps``).
    ``randomisation``: domain randomisation of every episode, a dict of ``depth_noise``,
    ``depth_dropout``, ``takeoff_offset``, ``takeoff_altitude_spread``, ``goal_distance_spread``
    (as the actors' flags of those names; none by default).
    ``render()`` returns the depth image (``render_mode="depth_array"``, u8[80, 100]) or the
    same as grey RGB (``"rgb_array"``).
    """

    metadata = {"render_modes": ["depth_array", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        world: str = "world1",
        world_seed: int = 0,
        scene: Optional[str] = None,
        max_steps: Optional[int] = None,
        render_mode: Optional[str] = "depth_array",
        randomisation: Optional[dict] = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: one of {self.metadata['render_modes']}")
        self._env = _native.Env(world, world_seed, scene, max_steps, _json(randomisation))
        self.observation_space, self.action_space = _spaces()
        self.render_mode = render_mode

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """``seed`` seeds the environment's generator, the Gymnasium way (each episode's seed is
        drawn from it); ``options={"episode_seed": k}`` flies exactly episode ``k`` (the goal and
        heading td3fd's own evaluations use for that seed: ``td3fd eval`` flies 10000, 10001, …)."""
        super().reset(seed=seed)
        episode_seed = _seed_from(self.np_random)
        if options and "episode_seed" in options:
            episode_seed = int(options["episode_seed"])
        depth, state = self._env.reset(episode_seed)
        return {"depth": depth, "state": state}, {"episode_seed": episode_seed, "goal": self._env.goal}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        depth, state, reward, terminated, truncated, info = self._env.step(action.tolist())
        return {"depth": depth, "state": state}, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        depth = self._env.render()
        if self.render_mode == "rgb_array":
            return np.repeat(depth[:, :, None], 3, axis=2)
        return depth

    def expert_action(self) -> np.ndarray:
        """The expert planner's action for the current state (it sees the whole world)."""
        return np.asarray(self._env.expert_action(), dtype=np.float32)

    @property
    def max_steps(self) -> int:
        return self._env.max_steps


class ExpertPolicy:
    """The classical planner that records td3fd's demonstrations, as a policy of an env:
    ``action = ExpertPolicy(env)(observation)`` (the observation is not needed: the expert
    plans from the world itself)."""

    def __init__(self, env: gymnasium.Env):
        self.env = env.unwrapped
        if not isinstance(self.env, Td3fdEnv):
            raise TypeError(f"the expert flies td3fd environments, not {type(self.env).__name__}")

    def __call__(self, observation: Any = None) -> np.ndarray:
        return self.env.expert_action()


class Td3fdVectorEnv(VectorEnv):
    """``num_envs`` environments of one world, stepped together in Rust with the GIL released,
    spread over ``threads`` threads (default: one per core).

    Next-step autoreset (Gymnasium's default): an environment whose episode ended on one step is
    reset on the next (that step's action ignored, reward 0, neither flag set).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        world: str = "world1",
        world_seed: int = 0,
        scene: Optional[str] = None,
        max_steps: Optional[int] = None,
        threads: Optional[int] = None,
        render_mode: Optional[str] = None,
        randomisation: Optional[dict] = None,
    ):
        if render_mode is not None:
            raise ValueError("the vector environment does not render; render one Td3fdEnv instead")
        self._envs = _native.VecEnv(num_envs, world, world_seed, scene, max_steps, threads, _json(randomisation))
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._np_random = None

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        if seed is not None:
            self._np_random, _ = gymnasium.utils.seeding.np_random(seed)
        elif self._np_random is None:
            self._np_random, _ = gymnasium.utils.seeding.np_random()
        depth, state = self._envs.reset(_seed_from(self._np_random))
        return {"depth": depth, "state": state}, {}

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float32).reshape(self.num_envs, _native.ACTION_DIM)
        depth, state, reward, terminated, truncated, outcome = self._envs.step(actions)
        return {"depth": depth, "state": state}, reward, terminated, truncated, {"outcome": np.array(outcome, dtype=object)}
