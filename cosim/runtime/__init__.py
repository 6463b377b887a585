"""The orchestrator: lifecycle and one control round as named stages."""
