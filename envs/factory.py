"""Build any environment of the study by its short name, seeded from the run's seed."""

from __future__ import annotations

import logging

import gymnasium as gym

log = logging.getLogger("envs.mujoco")

BIMODAL_ID = "aectl/Bimodal-v0"

# Short name -> (gymnasium id, default keyword arguments). The thesis ran MuJoCo -v2, which gymnasium
# no longer ships; v5 is the maintained version. A sweep may override both id and kwargs.
ENVIRONMENTS: dict[str, tuple[str, dict]] = {
    "Bimodal": (BIMODAL_ID, {}),
    "Pendulum": ("Pendulum-v1", {}),
    "HalfCheetah": ("HalfCheetah-v5", {}),
    "Hopper": ("Hopper-v5", {}),
    "Ant": ("Ant-v5", {}),
}


class UnknownEnvironment(ValueError):
    pass


def register_bimodal() -> None:
    if BIMODAL_ID not in gym.registry:
        gym.register(id=BIMODAL_ID, entry_point="envs.bimodal:BimodalEnv")


def resolve(name: str, env_id: str | None = None) -> str:
    """The gymnasium id for a short name (or any registered gymnasium id used directly)."""
    register_bimodal()
    if env_id:
        try:
            gym.spec(env_id)
        except (gym.error.Error, ImportError) as error:  # "module:Env-v0" imports the module
            raise UnknownEnvironment(f"unknown gymnasium id {env_id!r}: {error}") from None
        return env_id
    if name in ENVIRONMENTS:
        return ENVIRONMENTS[name][0]
    if name in gym.registry:
        return name
    known = ", ".join(ENVIRONMENTS)
    raise UnknownEnvironment(f"unknown environment {name!r} (known: {known}, or any gymnasium id)")


def _forward_mujoco_warning(message: str) -> None:
    (log.debug if "deprecated" in message else log.warning)("MuJoCo: %s", message.strip())


def _route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to logging instead of a MUJOCO_LOG.TXT in the user's directory.

    The Ant model of gymnasium uses a compiler attribute MuJoCo 4 calls deprecated; that notice is
    noise to a user, so it goes to debug. Simulation warnings (instabilities) stay warnings.
    """
    import mujoco

    if mujoco.get_mju_user_warning() is not _forward_mujoco_warning:
        mujoco.set_mju_user_warning(_forward_mujoco_warning)


def make_env(name: str, seed: int | None = None, env_id: str | None = None, **kwargs) -> gym.Env:
    """Make the environment ``name`` with its default kwargs updated by ``kwargs``.

    When ``seed`` is given the environment's reset generator and action space are seeded with it, so
    the first ``reset()`` call needs no seed of its own.
    """
    gym_id = resolve(name, env_id)
    if "mujoco" in str(gym.spec(gym_id).entry_point):
        _route_mujoco_warnings()
    defaults = ENVIRONMENTS.get(name, (gym_id, {}))[1]
    try:
        env = gym.make(gym_id, **{**defaults, **kwargs})
    except Exception as error:  # TypeError, gymnasium's assertions, a custom environment's own checks
        message = (str(error).splitlines() or [""])[0]
        raise UnknownEnvironment(f"environment {name!r} rejected its arguments: "
                                 f"{type(error).__name__}: {message}") from None
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
