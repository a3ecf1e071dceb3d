"""gtfp.data: CrowdNav expert demonstrations and ETH-UCY windows, both in the :mod:`gtfp.keys` contract."""
from gtfp.data.demonstrations import DemoConfig, collect_episodes, load_demonstrations, make_windows, split_episodes
from gtfp.data.eth_ucy import eth_ucy_files, load_eth_ucy, random_rotation

__all__ = [
    "DemoConfig",
    "collect_episodes",
    "load_demonstrations",
    "make_windows",
    "split_episodes",
    "eth_ucy_files",
    "load_eth_ucy",
    "random_rotation",
]
