"""Perfect-channel evaluation of a trained policy (``cosim evaluate``).

K episodes are flown as K environments of one batched :class:`~cosim.world.World`, with the
fixed control interval ``control.training_interval_s`` and every message delivered at once
(the co-simulated evaluation over emulated links is ``cosim run``). Actions are deterministic
(the mode of each actor's Gaussian, squashed). Start configurations and wind come from a
generator seeded with ``seed + EVAL_SEED_OFFSET``, a stream training never uses (training
derives its generators as ``seed * 1000 + 1..4``, see :mod:`cosim.train`, and selects its
best checkpoint on ``seed + VALIDATION_SEED_OFFSET``), so the starts are held out: continuous
random positions, neither trained on nor used for model selection.

The metrics are those of DESIGN.md, pooled over the K episodes (:func:`cosim.world.summarize`).
"""

from __future__ import annotations

from typing import Any

import torch

from .policy import Policy, load_shipped
from .scenario import Scenario
from .world import World, WorldParams, summarize

__all__ = ["EVAL_SEED_OFFSET", "VALIDATION_SEED_OFFSET", "evaluate", "evaluate_policy",
           "JSON_KEYS"]

EVAL_SEED_OFFSET = 7_777_777
VALIDATION_SEED_OFFSET = 5_555_555  # checkpoint selection during training: not the test starts
JSON_KEYS = (
    "arrived_fraction",
    "collision_risk",
    "collision_events",
    "travel_time_mean_s",
    "travel_time_max_s",
    "episodes",
)


@torch.no_grad()
def evaluate_policy(
    scn: Scenario,
    policy: Policy,
    episodes: int | None = None,
    seed: int | None = None,
    offset: int | None = None,
) -> dict[str, Any]:
    """Fly ``policy`` on ``scn`` for ``episodes`` held-out starts; the summary dict
    (:data:`JSON_KEYS`). The starts come from seed ``seed + offset`` (default
    :data:`EVAL_SEED_OFFSET`; training's validation uses :data:`VALIDATION_SEED_OFFSET`)."""
    k = int(scn.evaluation.episodes if episodes is None else episodes)
    if k < 1:
        raise ValueError(f"--episodes: must be >= 1, got {k}")
    params = WorldParams.from_config(scn.world)
    if policy.num_uavs != params.num_uavs:
        raise ValueError(
            f"world.num_uavs: the scenario has {params.num_uavs} UAVs, the policy was trained "
            f"for {policy.num_uavs}"
        )
    base = int(scn.seed if seed is None else seed)
    gen = torch.Generator().manual_seed(base + (EVAL_SEED_OFFSET if offset is None else offset))
    world = World(params, n_envs=k)
    obs = world.reset(gen)
    dt = float(scn.control.training_interval_s)
    agents, helper = policy.agents, policy.helper
    while not bool(world.done.all()):
        x = agents.actor_embed(obs)
        m, _ = helper("policy", x)
        a, _ = agents.act(x, m, deterministic=True)
        obs, _, _ = world.step(a, dt, gen)
    out = summarize(world.metrics())
    out["episodes"] = k
    return {key: out[key] for key in JSON_KEYS}


def evaluate(
    scn: Scenario,
    method: str,
    policy_path: str | None = None,
    episodes: int | None = None,
    seed: int | None = None,
) -> dict[str, Any]:
    """Evaluate the shipped policy of ``method`` (or the file ``policy_path``)."""
    policy = load_shipped(method) if policy_path is None else Policy.load(policy_path)
    if policy.method != method:
        raise ValueError(
            f"--method: the policy file holds a {policy.method!r} policy, not {method!r}"
        )
    return evaluate_policy(scn, policy, episodes=episodes, seed=seed)
