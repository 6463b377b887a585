"""UAV side: per-agent (or shared) SAC networks, the learner, the replay buffer, the agent node."""
