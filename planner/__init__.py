"""Planning in the latent model's space (paper, Algorithm 1); built in the planner issue.

It imports ``zforce.common`` only; actors import it.
"""
