"""Stable-Baselines3's DDPG and SAC at aectl's settings on Pendulum: the peer that
benchmarks/agents.py and benchmarks/sb3_comparison.py measure aectl against.

Matched settings (aectl's defaults, agents/ddpg.py, agents/soft_actor_critic.py, aectl/config.py):
batch 32; replay buffer 1e6 (aectl allocates min(buffer, train steps); SB3 allocates 1e6 with
np.zeros, which touches no memory it does not use); one update per environment step from the
first step at which the buffer holds more than a batch, step 33 (SB3: learning_starts=32, its
condition being num_timesteps > learning_starts), so both make N - 32 updates; gamma 0.99; tau
0.01; Adam with aectl's two learning rates (actor / critic: DDPG 1e-4 / 1e-3, SAC 1e-3 / 1e-2;
SB3 takes one rate for all, so ``_TwoRates`` below sets the actor's after SB3 sets its schedule at
every update, the work SB3 does anyway); ReLU layers of 200 units, two hidden layers per network.
DDPG: OU noise theta 0.15, sigma 0.2 in action units, reset every episode (SB3 adds its noise to
the action scaled to [-1, 1], so sigma there is 0.2 / half the action range, 0.1 on Pendulum, with
dt=1); one critic and no target-policy smoothing (SB3's DDPG is TD3 with those turned off). SAC:
one Q network (n_critics=1), a fixed temperature ent_coef = 1 / reward_scale (aectl folds it into
the reward: scaling rewards by c is a temperature of 1 / c; SB3 learns Q / c), no automatic
temperature.

What still differs (architecture and incidentals; each engine's own way, not a setting):
  * DDPG: aectl's is one network with a shared first layer, state -> FC 200, feeding the actor's
    FC 200 -> action and the critic's concat(features, a) -> FC 200 -> 1 (the action joins late),
    with one target copy of the whole network. SB3 has separate actor and critic MLPs
    (net_arch pi=[200, 200], qf=[200, 200]; its critic takes concat(s, a) at the input) and
    separate target copies: one more 200-unit first layer forward and backward per pass.
  * SAC: aectl's is the first version (Haarnoja et al. 2018): policy, Q, a state-value network V
    and a target V (the Q target is c r + gamma V_target(s')). SB3's is the later version: policy,
    Q and a target Q, whose target r + gamma (Q_target(s', a') - alpha log pi(a'|s')) samples a
    next action from the policy. aectl's Q takes the action late (state -> FC 200 -> concat(a) ->
    FC 200 -> 1); SB3's at the input. Policy: both 200-200 with a tanh-squashed Gaussian; aectl's
    log-std is tanh-bounded in [-1, 1], SB3's clipped to [-20, 2].
  * Exploration before learning starts: SB3 acts uniformly at random for its first 32 steps;
    aectl acts with its policy (and DDPG's noise) from step 1.
  * Initialisation: aectl's uniform +-sqrt(3 / fan-in) hidden and +-3e-3 output layers; SB3's
    PyTorch defaults. Optimiser: aectl's fused Adam (agents/networks.py), SB3's torch.optim.Adam.
  * SB3 wraps the environment in a Monitor and a DummyVecEnv, and logs its losses every update.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from aectl.config import RunConfig

GYM_ID = "Pendulum-v1"


def available() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def version() -> str:
    import stable_baselines3
    return stable_baselines3.__version__


def sb3_model(agent: str, seed: int):
    """SB3's DDPG or SAC at aectl's default settings of ``agent`` (the module docstring), one run."""
    from stable_baselines3 import DDPG, SAC
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    aectl = RunConfig.build(agent, "Pendulum")   # its parameters and batch / buffer sizes
    params, protocol = aectl.params, aectl.protocol
    env = gym.make(GYM_ID)
    common = dict(learning_rate=params["critic_lr"], buffer_size=protocol["buffer_size"],
                  learning_starts=protocol["batch_size"], batch_size=protocol["batch_size"],
                  tau=params["tau"], gamma=params["gamma"], train_freq=1, gradient_steps=1,
                  verbose=0, seed=seed, device="cpu")
    if agent == "ddpg":
        half_range = float((env.action_space.high - env.action_space.low)[0]) / 2
        dim = env.action_space.shape[0]
        noise = OrnsteinUhlenbeckActionNoise(mean=np.zeros(dim), sigma=np.full(dim, 0.2 / half_range),
                                             theta=0.15, dt=1)
        model = _two_rates(DDPG)("MlpPolicy", env, action_noise=noise,
                                 policy_kwargs=dict(net_arch=dict(pi=[200, 200], qf=[200, 200])), **common)
    elif agent == "sac":
        model = _two_rates(SAC)("MlpPolicy", env, ent_coef=1.0 / params["reward_scale"],
                                policy_kwargs=dict(net_arch=[200, 200], n_critics=1), **common)
    else:
        raise ValueError(f"no SB3 counterpart for agent {agent!r} (known: ddpg, sac)")
    model.actor_lr = params["actor_lr"]
    return model


def _two_rates(algorithm):
    """SB3's ``algorithm`` with one learning rate for the actor and another for the critic."""
    from stable_baselines3.common.utils import update_learning_rate

    class TwoRates(algorithm):
        actor_lr: float

        def _update_learning_rate(self, optimizers) -> None:
            super()._update_learning_rate(optimizers)  # the critic's rate (learning_rate) and SB3's log
            update_learning_rate(self.actor.optimizer, self.actor_lr)

    TwoRates.__name__ = f"TwoRates{algorithm.__name__}"
    return TwoRates
