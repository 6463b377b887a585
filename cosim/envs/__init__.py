"""The control round with the emulated radio as an environment for other learners: TorchRL
(:func:`make_torchrl_env`, batched, ``pip install -e ".[rl]"``) and PettingZoo
(:func:`make_pettingzoo_env`, one environment). Both wrap :mod:`cosim.envs.core`, one
implementation over :class:`cosim.runtime.batched.BatchedRound`; docs/environments.md
describes the observations, the actions, the two ways to communicate and the discount.

The TorchRL modules load only when asked for, so that the package imports without the extra.
"""

from __future__ import annotations

from cosim.envs.core import COMMS, RadioEnvCore

__all__ = ["COMMS", "RadioEnvCore", "make_pettingzoo_env", "make_torchrl_env"]


def make_torchrl_env(scenario, num_envs: int = 1, comm: str = "raw", policy=None, *,
                     vector_dim: int | None = None, seed: int = 0):
    """A TorchRL ``EnvBase`` of ``num_envs`` environments of ``scenario`` (a path or a loaded
    :class:`~cosim.scenario.Scenario`) through the batched round with its radio.

    ``comm="helper"``: the method of ``policy`` (a policy file's path, a
    :class:`~cosim.policy.Policy`, or None: the shipped one of the scenario's method) runs at
    the base station; the action is the control (2). ``comm="raw"``: the action is the
    control and a vector of ``vector_dim`` floats (default 8) that the agent uploads; each
    agent receives the others' vectors. ``seed``: until ``set_seed``."""
    try:
        from cosim.envs.torchrl_env import RadioRoundEnv
    except ImportError as exc:  # the optional extra is missing
        raise ImportError(f"make_torchrl_env needs torchrl and tensordict: pip install -e "
                          f"'.[rl]' ({exc})") from None
    return RadioRoundEnv(RadioEnvCore(scenario, num_envs, comm, policy, vector_dim, seed))


def make_pettingzoo_env(scenario, comm: str = "raw", policy=None, *,
                        vector_dim: int | None = None, seed: int = 0):
    """A PettingZoo ``ParallelEnv`` of one environment of ``scenario`` through the same round
    (arguments as :func:`make_torchrl_env`)."""
    from cosim.envs.pettingzoo_env import RadioParallelEnv

    return RadioParallelEnv(RadioEnvCore(scenario, 1, comm, policy, vector_dim, seed))
