"""The radio: channel state and the SimPy link emulator (ages, energy, stale copies)."""
