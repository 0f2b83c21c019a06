"""ppt's task for other RL tools: Gymnasium environments (registered on import) and a Brax environment.

``gymnasium.make("ppt/OneStep-v0")`` / ``gymnasium.make("ppt/Multistep-v0")`` and their vector forms
(``gymnasium.make_vec(..., num_envs=N)``): ``ppt.envs.gymnasium_env``. ``ppt.envs.brax_env.BraxEnv``:
the same task as a ``brax.envs.base.Env`` (imported on demand: Brax is slow to import).

The ids exist once this module is imported. Gymnasium 1.x loads no third-party plugins (its
``gymnasium.envs`` entry-point group went with 1.0), so a program that imports only Gymnasium
names the module in the id instead: ``gymnasium.make("ppt.envs:ppt/OneStep-v0")`` imports it, then
makes the environment (``make_vec`` too).
"""

from gymnasium.envs.registration import register, registry

_IDS = {"ppt/OneStep-v0": "OneStep", "ppt/Multistep-v0": "Multistep"}

for _id, _name in _IDS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point=f"ppt.envs.gymnasium_env:{_name}Env",
            vector_entry_point=f"ppt.envs.gymnasium_env:{_name}VectorEnv",
        )

_LAZY = {
    "OneStepEnv": "gymnasium_env", "MultistepEnv": "gymnasium_env", "OneStepVectorEnv": "gymnasium_env",
    "MultistepVectorEnv": "gymnasium_env", "BraxEnv": "brax_env",
}  # fmt: skip


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"ppt.envs.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'ppt.envs' has no attribute {name!r}")
