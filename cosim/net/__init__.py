"""Bytes on the wire: codec, keys, zenoh sessions, the node host."""
