"""Benchmark: stacked per-agent SAC networks (``SACAgents``) vs a Python loop over agents
(``LoopAgents``, the reference implementation).

Two measurements, both implementations timed in the same run with the same weights:

1. **Update step**: one full forward + backward + Adam step of all four networks (policy, Q1,
   Q2, V) for N agents on a batch of transitions (default 256). The helper is left out: the
   messages are a fixed random tensor of the MHA_3 / ISHA_3 size (63), so only the agents'
   networks are timed. Loss: policy ``E[log pi + |a|^2]`` through the reparameterised action,
   and squared errors for Q1, Q2, V against a fixed target.
2. **Actor forward per control round**: no batch dims (one observation per UAV), encoder +
   head + deterministic tanh action, under ``inference_mode``.

Adam uses ``fused=True`` when this PyTorch supports it on CPU, else ``foreach=True``.

Run:  python benchmarks/bench_networks.py [--threads 2] [--batch 256] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from agents.networks import KINDS, SACAgents
from agents.spaces import ACT_DIM, OBS_DIM

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference_agents import LoopAgents  # noqa: E402  (the test suite's loop reference)

MSG_DIM = 63  # MHA_3 / ISHA_3 message size


def _adam(params: list[torch.nn.Parameter]) -> tuple[torch.optim.Optimizer, str]:
    try:
        opt = torch.optim.Adam(params, lr=3e-4, fused=True)
        probe = torch.nn.Parameter(torch.zeros(1))
        probe.grad = torch.zeros(1)
        torch.optim.Adam([probe], fused=True).step()
        return opt, "fused"
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=3e-4, foreach=True), "foreach"


def _time_pair(
    fa: Callable[[], object], fb: Callable[[], object], reps: int, warmup: int
) -> tuple[tuple[float, float], tuple[float, float]]:
    """(median, min) seconds per call of ``fa`` and of ``fb``.

    The two are called alternately (a, b, a, b, ...) so that load from other processes on a
    shared machine hits both alike; the minimum is the less noisy estimate there.
    """
    for _ in range(warmup):
        fa()
        fb()
    sa: list[float] = []
    sb: list[float] = []
    for _ in range(reps):
        for fn, samples in ((fa, sa), (fb, sb)):
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
    return (statistics.median(sa), min(sa)), (statistics.median(sb), min(sb))


def _stacked_loss(m: SACAgents, obs, act, msg, target) -> torch.Tensor:
    x = m.actor_embed(obs)
    a, logp = m.act(x, msg)
    xq1, xq2 = m.q_embed(obs, act)
    q1, q2 = m.q_values(xq1, msg, xq2, msg)
    v = m.v_value(m.v_embed(obs), msg)
    return (
        (logp + a.square().sum(-1)).mean()
        + (q1 - target).square().mean()
        + (q2 - target).square().mean()
        + (v - target).square().mean()
    )


def _loop_loss(m: LoopAgents, obs, act, msg, target) -> torch.Tensor:
    x = m.actor_embed(obs)
    a, logp = m.act(x, msg)
    sa = torch.cat((obs, act), -1)
    q1 = m.head("q1", m.embed("q1", sa), msg).squeeze(-1)
    q2 = m.head("q2", m.embed("q2", sa), msg).squeeze(-1)
    v = m.head("v", m.embed("v", obs), msg).squeeze(-1)
    return (
        (logp + a.square().sum(-1)).mean()
        + (q1 - target).square().mean()
        + (q2 - target).square().mean()
        + (v - target).square().mean()
    )


def bench_update(n: int, batch: int, reps: int, warmup: int):
    torch.manual_seed(0)
    stacked = SACAgents(n, MSG_DIM)
    loop = LoopAgents.from_stacked(stacked)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(batch, n, OBS_DIM, generator=g)
    act = torch.rand(batch, n, ACT_DIM, generator=g) * 2 - 1
    msg = torch.randn(batch, n, MSG_DIM, generator=g)
    target = torch.randn(batch, n, generator=g)

    # same weights, same noise -> same loss (sanity check that we time the same computation)
    torch.manual_seed(2)
    ls = _stacked_loss(stacked, obs, act, msg, target)
    torch.manual_seed(2)
    ll = _loop_loss(loop, obs, act, msg, target)
    torch.testing.assert_close(ls, ll, rtol=1e-4, atol=1e-4)

    opt_s, kind = _adam(list(stacked.kind_parameters(*KINDS)))
    opt_l, _ = _adam(list(loop.parameters()))

    def step_stacked():
        opt_s.zero_grad(set_to_none=True)
        _stacked_loss(stacked, obs, act, msg, target).backward()
        opt_s.step()

    def step_loop():
        opt_l.zero_grad(set_to_none=True)
        _loop_loss(loop, obs, act, msg, target).backward()
        opt_l.step()

    t_s, t_l = _time_pair(step_stacked, step_loop, reps, warmup)
    return t_s, t_l, kind


def bench_actor(n: int, reps: int, warmup: int):
    torch.manual_seed(0)
    stacked = SACAgents(n, MSG_DIM)
    loop = LoopAgents.from_stacked(stacked)
    obs = torch.randn(n, OBS_DIM)
    msg = torch.randn(n, MSG_DIM)

    def round_stacked():
        with torch.inference_mode():
            return stacked.act(stacked.actor_embed(obs), msg, deterministic=True)[0]

    def round_loop():
        with torch.inference_mode():
            return loop.act(loop.actor_embed(obs), msg, deterministic=True)[0]

    torch.testing.assert_close(round_stacked(), round_loop())
    return _time_pair(round_stacked, round_loop, reps, warmup)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    parser.add_argument("--batch", type=int, default=256, help="update batch size (256)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    update_reps, actor_reps = (5, 50) if args.quick else (20, 300)
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"threads={torch.get_num_threads()}, msg dim {MSG_DIM}"
        "; median and min over interleaved reps"
    )

    hdr = (
        f"{'N':>5} {'stacked med':>12} {'loop med':>10} {'ratio':>7}"
        f" {'stacked min':>12} {'loop min':>10} {'ratio':>7}"
    )

    def row(n, t_s, t_l, scale):
        return (
            f"{n:>5} {scale * t_s[0]:>12.2f} {scale * t_l[0]:>10.2f} {t_l[0] / t_s[0]:>6.1f}x"
            f" {scale * t_s[1]:>12.2f} {scale * t_l[1]:>10.2f} {t_l[1] / t_s[1]:>6.1f}x"
        )

    print(
        f"\nUpdate step: fwd+bwd+Adam, all 4 networks, batch {args.batch} [ms; ratio loop/stacked]"
    )
    print(hdr)
    kinds = set()
    for n in (4, 16, 64):
        reps = max(3, update_reps // (1 + n // 32))
        t_s, t_l, kind = bench_update(n, args.batch, reps, warmup=2)
        kinds.add(kind)
        print(row(n, t_s, t_l, 1e3))
    print(f"(Adam: {', '.join(sorted(kinds))})")

    print("\nActor forward per control round: no batch dims, deterministic [us; loop/stacked]")
    print(hdr)
    for n in (4, 16, 64, 256):
        reps = max(20, actor_reps // (1 + n // 64))
        t_s, t_l = bench_actor(n, reps, warmup=10)
        print(row(n, t_s, t_l, 1e6))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
