"""The driving world of sleepcruise: maps, traffic, ego dynamics, wrist model, gymnasium env.

Importing ``envs`` registers the gymnasium env ``SleepCruise-v0``::

    import gymnasium, envs
    env = gymnasium.make("SleepCruise-v0", config={"traffic": {"density_veh_per_km": 5}})
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "SleepCruise-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="envs.gym.env:SleepCruiseEnv", disable_env_checker=False)

__all__ = ["ENV_ID"]
