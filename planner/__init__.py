"""Model-predictive control with the latent model (paper, Algorithm 1) and its baselines.

It imports ``zforce.common`` only; the ``mpc`` actor behaviour (actors/behaviours/mpc.py) calls it.
"""
