"""Orchestrator: scenarios, scheduler, transport, world, training, evaluation, CLI."""
