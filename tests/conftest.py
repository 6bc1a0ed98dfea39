"""Settings for the test process itself (the processes the tests start take theirs from the config)."""

import torch

# One intra-op thread, as every zforce process runs (actor.torch_threads = learner.torch_threads
# = 1): the in-process model tests use tensors far too small to gain from a second thread, and
# on 2 cores that other processes also use, torch's spinning worker threads made them 10-20x
# slower (test_model's latent overfit: 33 s instead of 1.6 s); on idle cores it is the same.
torch.set_num_threads(1)
