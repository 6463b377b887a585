"""What the radio-trained actors do with the radio context: each shipped radio-trained policy
flies the same held-out starts at its gate power through the batched round twice, as shipped
and with the actor's first-layer weights that read the context (the last ``context_dim``
inputs, after the embedding and the message) set to zero. Prints how far the flight moved, the
risk both ways, and the weights' mean magnitude against all inputs'.

    python results/crossing_radio/context_ablation.py [--episodes 100]
"""

from __future__ import annotations

import argparse
import copy

import torch
from study import GATE_POWER, METHODS  # this folder's study

from cosim import scenario as scn_mod
from cosim.jobs.evaluate import rollout
from cosim.jobs.train import set_threads
from cosim.plant.metrics import summarize
from cosim.policy import Policy, load_shipped


def without_context(policy: Policy) -> Policy:
    """A copy whose actor ignores the radio context."""
    pol = copy.deepcopy(policy)
    head = pol.agents.policy
    with torch.no_grad():
        head.head.layers[0].weight[..., -head.context_dim:, :] = 0.0
    return pol


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    set_threads(1)
    print("| method (gate power) | moved (m) | risk | risk, context zeroed | arrived / zeroed | "
          "context weights | all weights |")
    print("|---|---|---|---|---|---|---|")
    for m, power in ((m, GATE_POWER[m]) for m in METHODS):
        scn = scn_mod.load(scn_mod.builtin_path("crossing_radio"),
                           [f"radio.downlink.power_dbm={power}"])
        pol = load_shipped(m, "crossing_radio")
        w = pol.agents.policy.head.layers[0].weight.detach()
        runs = [rollout(scn, p, args.episodes, None, channel="emulated")
                for p in (pol, without_context(pol))]
        moved = torch.linalg.vector_norm(runs[1]["final_position_m"]
                                         - runs[0]["final_position_m"], dim=-1).mean()
        s = [summarize(r) for r in runs]
        print(f"| {m} ({power} dBm) | {float(moved):.2f} | {s[0]['collision_risk']:.4f} | "
              f"{s[1]['collision_risk']:.4f} | {s[0]['arrived_fraction']:.3f} / "
              f"{s[1]['arrived_fraction']:.3f} | "
              f"{float(w[..., -pol.agents.policy.context_dim:, :].abs().mean()):.4f} | "
              f"{float(w.abs().mean()):.4f} |", flush=True)


if __name__ == "__main__":
    main()
