"""The radio context a UAV's head may read beside its message (``world.observe_message_age``).

Over the emulated radio a UAV does not know, from the message alone, whether it is this
round's or one held from rounds ago, nor how long its rounds now last. With the context its
actor and critics read three more numbers after the message, all known to the UAV itself
when it acts (no oracle):

* the held message's age in rounds: 0 when this round's downlink arrived, k - r when it
  holds round r's; capped at :data:`AGE_CAP_ROUNDS` and divided by it (1: no message yet);
* the same age in simulated seconds, t_k - t_r, capped at :data:`AGE_CAP_S` and divided by it;
* the last control interval in seconds, t_k - t_{k-1} (0 in an episode's first round).

Under the perfect channel the message is always this round's (ages 0) and the interval the
training interval. One function computes it for every engine (the agent node, the batched
round, training), in float64 and then float32, so the engines agree bit for bit.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AGE_CAP_ROUNDS", "AGE_CAP_S", "CONTEXT_DIM", "message_context"]

CONTEXT_DIM = 3
AGE_CAP_ROUNDS = 10.0
AGE_CAP_S = 2.0


def message_context(has: np.ndarray | bool, age_rounds, age_s, last_interval_s) -> np.ndarray:
    """``(..., CONTEXT_DIM)`` float32 from ``has`` (the UAV holds a message) and the ages and
    interval (broadcast together; ages are ignored where ``has`` is false)."""
    has = np.asarray(has, dtype=bool)
    rounds = np.where(has, np.minimum(np.asarray(age_rounds, np.float64), AGE_CAP_ROUNDS),
                      AGE_CAP_ROUNDS) / AGE_CAP_ROUNDS
    secs = np.where(has, np.minimum(np.asarray(age_s, np.float64), AGE_CAP_S),
                    AGE_CAP_S) / AGE_CAP_S
    interval = np.asarray(last_interval_s, np.float64)
    rounds, secs, interval = np.broadcast_arrays(rounds, secs, interval)
    return np.stack((rounds, secs, interval), axis=-1).astype(np.float32)


def perfect_context(has_message: bool, time_s, interval_s: float, n_uavs: int):
    """The context under the perfect channel, ``(E, N, CONTEXT_DIM)`` as a torch tensor: the
    message is this round's (ages 0; a policy without a message holds none), the interval
    ``interval_s`` after an episode's first round (``time_s`` (E,) the environments' clocks)."""
    import torch  # here only: the agent node reads this module with numpy alone

    t = np.asarray(time_s.cpu() if isinstance(time_s, torch.Tensor) else time_s, np.float64)
    last = np.where(t > 0.0, float(interval_s), 0.0)[:, None]
    return torch.from_numpy(message_context(np.full((t.shape[0], n_uavs), has_message), 0, 0.0,
                                            last))
