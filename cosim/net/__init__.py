"""Bytes on the wire: codec, keys, zenoh sessions, the Bus to the nodes, the node host."""
