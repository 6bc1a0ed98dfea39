"""Actor processes: environments, a behaviour (random, ppo), chunks out, weights in."""
