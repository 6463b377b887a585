"""UAV side: kinematics, per-agent SAC networks, the learner and the agent node."""
