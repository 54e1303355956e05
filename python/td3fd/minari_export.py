"""A td3fd demonstration file as a Minari dataset (the offline-RL format that succeeded D4RL).

    python -m td3fd.minari_export DEMOS.safetensors --dataset-id td3fd/world1/expert-v0 [--world world1]

or from Python, ``td3fd.minari_export.export(path, dataset_id)``. Each episode of the file
becomes one Minari episode: observations ``{"depth", "state"}`` (its n + 1 observations: every s,
then the last s'), actions, rewards, terminations and truncations exactly as recorded (frames
are stored losslessly, not JPEG-encoded). The dataset names its environment
(``td3fd/World1-v0`` for world1, …), so ``dataset.recover_environment()`` gives the env it was
flown in. Needs ``pip install "td3fd[minari]"``. The dataset goes where Minari keeps them
(``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``).
"""

import argparse
from typing import Optional

import numpy as np

from . import WORLDS, _native
from .envs import _spaces

#: Built-in world → its Gymnasium id.
ENV_IDS = {world: env_id for env_id, world in WORLDS.items()}


def episodes(demos: dict):
    """The demonstration file's transitions, cut into episodes of Minari's layout. Raises
    ValueError if an episode's steps do not chain (s of a step = s' of the one before)."""
    import minari.data_collector as dc

    episode = demos["episode"]
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[starts[1:], len(episode)]
    for k, (a, b) in enumerate(zip(starts, ends)):
        if not (np.array_equal(demos["state"][a + 1 : b], demos["next_state"][a : b - 1]) and np.array_equal(demos["depth"][a + 1 : b], demos["next_depth"][a : b - 1])):
            raise ValueError(f"episode {int(episode[a])}: its steps do not chain (s is not the previous s'), so it has no single observation sequence")
        observations = {
            "depth": np.concatenate([demos["depth"][a : a + 1], demos["next_depth"][a:b]]),
            "state": np.concatenate([demos["state"][a : a + 1], demos["next_state"][a:b]]),
        }
        yield dc.EpisodeBuffer(
            id=k,
            observations=observations,
            actions=demos["action"][a:b],
            rewards=demos["reward"][a:b].astype(np.float64),
            terminations=demos["terminated"][a:b],
            truncations=demos["truncated"][a:b],
        )


def export(demos_path: str, dataset_id: str, world: Optional[str] = None, description: Optional[str] = None, author: Optional[str] = None):
    """Writes the demonstration file at ``demos_path`` as the Minari dataset ``dataset_id``;
    returns the dataset. ``world`` (default: the file's own ``world`` metadata, else world1)
    names the environment the dataset is recorded in."""
    import gymnasium
    import minari

    demos = _native.load_demos(demos_path)
    world = world or demos["metadata"].get("world", "world1")
    env_id = ENV_IDS.get(world)
    if env_id is None:
        raise ValueError(f"world {world!r}: one of {sorted(ENV_IDS)} (a scene-file world has no registered id)")
    observation_space, action_space = _spaces()
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=list(episodes(demos)),
        env=gymnasium.spec(env_id),
        observation_space=observation_space,
        action_space=action_space,
        algorithm_name=f"td3fd expert planner ({demos['metadata'].get('policy', 'expert')})",
        author=author,
        description=description or f"td3fd demonstrations from {demos_path}: {len(demos['reward'])} transitions of the expert planner in {world}",
        data_format="hdf5",
        jpeg_encoding=False,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demos", help="a demonstration file (td3fd record-demos)")
    ap.add_argument("--dataset-id", required=True, help="e.g. td3fd/world1/expert-v0")
    ap.add_argument("--world", help="the world it was recorded in (default: the file's metadata)")
    ap.add_argument("--author")
    a = ap.parse_args()
    dataset = export(a.demos, a.dataset_id, world=a.world, author=a.author)
    print(f"{a.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")


if __name__ == "__main__":
    main()
