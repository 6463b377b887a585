"""Speed of the radio environments (cosim.envs): agent-steps per second of TorchRL rollouts
(random actions from the action spec, episodes restarting as they end) in both ways to
communicate, beside the round they wrap (the same steps without TensorDicts) and the
PettingZoo view of one environment.

An agent-step is one UAV's decision in one round (flying or landed: the batch keeps them):
E x N per step.

    python benchmarks/bench_envs.py [--scenario scenarios/crossing.yaml] [--envs 256]
        [--steps 60] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from cosim.envs import make_pettingzoo_env, make_torchrl_env
from cosim.envs.core import RadioEnvCore
from cosim.scenario import load

ROOT = Path(__file__).resolve().parents[1]


def _torchrl(scn, comm: str, envs: int, steps: int) -> float:
    env = make_torchrl_env(scn, num_envs=envs, comm=comm, seed=0)
    env.rollout(3, break_when_any_done=False)  # warm-up
    td = env.reset()
    t = time.perf_counter()  # the steps, the restarts as episodes end, the stacked result
    env.rollout(steps, break_when_any_done=False, auto_reset=False, tensordict=td)
    return steps * envs * env.n_agents / (time.perf_counter() - t)


def _core(scn, comm: str, envs: int, steps: int) -> float:
    core = RadioEnvCore(scn, envs, comm)
    gen = torch.Generator().manual_seed(0)
    core.reset()
    t = time.perf_counter()
    for _ in range(steps):
        s = core.step(torch.rand(envs, core.N, core.action_dim, generator=gen) * 2 - 1)
        if bool(s.done.any()):
            core.reset(s.done)
    return steps * envs * core.N / (time.perf_counter() - t)


def _pettingzoo(scn, comm: str, steps: int) -> float:
    env = make_pettingzoo_env(scn, comm)
    env.reset(seed=0)
    done, t = 0, time.perf_counter()
    while done < steps:
        if not env.agents:
            env.reset()
        env.step({a: env.action_space(a).sample() for a in env.agents})
        done += 1
    return steps * len(env.possible_agents) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "crossing.yaml"))
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scn = load(args.scenario)
    n = scn.world.num_uavs
    print(f"{scn.name}: N = {n}, DL {scn.radio.downlink.power_dbm:g} dBm, E = {args.envs}, "
          f"{args.steps} steps, torch threads {torch.get_num_threads()}")
    print(f"{'what':52} {'agent-steps/s':>14}")
    for comm in ("raw", "helper"):
        rows = {f"TorchRL rollout, comm={comm}": _torchrl(scn, comm, args.envs, args.steps),
                f"the core alone (no TensorDicts), comm={comm}":
                    _core(scn, comm, args.envs, args.steps),
                f"PettingZoo, E = 1, comm={comm}": _pettingzoo(scn, comm, args.steps)}
        for name, rate in rows.items():
            print(f"{name:52} {rate:14,.0f}")


if __name__ == "__main__":
    main()
