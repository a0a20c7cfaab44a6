"""EvA-RL training: the A2C + predictability-penalty algorithm and the driver that runs, checkpoints and resumes it."""
