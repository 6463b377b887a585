"""Base-station helper: message functions (Vanilla, MHA_K, ISHA_K) and the helper node."""
