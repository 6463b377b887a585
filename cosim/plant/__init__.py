"""The UAV world: kinematics, wind, reset/step/observe, metrics, the PettingZoo adapter."""
