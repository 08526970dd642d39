"""Gymnasium environments of ctgym, registered when ``ctgym`` is imported."""

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "register_envs"]

ENV_IDS = ("ctgym/RoboticCT-v0",)


def register_envs() -> None:
    """Register every ctgym environment id once (idempotent)."""
    if "ctgym/RoboticCT-v0" not in registry:
        register(
            id="ctgym/RoboticCT-v0",
            entry_point="ctgym.envs.robotic_ct_v0:RoboticCTEnv",
        )  # the env truncates itself at the config's env.max_episode_steps
