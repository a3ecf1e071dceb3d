"""gtfp.data: CrowdNav expert demonstrations and ETH-UCY windows, both in the :mod:`gtfp.keys` contract, and a
prioritized replay sampler that needs no TorchRL C++ extension."""
from gtfp.data.collection import DemoConfig
from gtfp.data.demonstrations import collect_episodes, load_demonstrations
from gtfp.data.windows import make_windows, split_episodes
from gtfp.data.augment import augment, jitter_histories, random_rotation
from gtfp.data.eth_ucy import eth_ucy_files, forecastable, load_eth_ucy
from gtfp.data.prioritized import TensorPrioritizedSampler
from gtfp.data.replay_tracks import ReplayEpisodes, replay_episodes

__all__ = [
    "DemoConfig",
    "collect_episodes",
    "load_demonstrations",
    "make_windows",
    "split_episodes",
    "augment",
    "eth_ucy_files",
    "forecastable",
    "jitter_histories",
    "load_eth_ucy",
    "random_rotation",
    "ReplayEpisodes",
    "replay_episodes",
    "TensorPrioritizedSampler",
]
