"""Base-station helper: message functions (none, Vanilla, MHA_K, ISHA_K) and the helper node."""

from helper.attention import isha_scores, normalize
from helper.messages import (
    ISHA,
    KINDS,
    MHA,
    HelperBank,
    NoMessage,
    Vanilla,
    build_message_fn,
    message_dim,
)

__all__ = [
    "build_message_fn",
    "message_dim",
    "HelperBank",
    "isha_scores",
    "normalize",
    "NoMessage",
    "Vanilla",
    "MHA",
    "ISHA",
    "KINDS",
]
