"""MCAP traces: schemas, Foxglove scenes, writer, reader."""
