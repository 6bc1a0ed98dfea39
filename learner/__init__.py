"""The learner process: intake and ledger, PPO, versioned weights, checkpoints."""
