"""Settings for the test process itself (the processes the tests start take theirs from the config)."""

import torch

# One intra-op thread, as every zforce process runs (actor.torch_threads = learner.torch_threads
# = 1): the in-process model tests use tensors far too small to gain from a second thread, and
# on the shared 2-core CI machine (where the actor, learner and recorder of the process tests
# compete for the same cores) torch's spinning worker threads made them up to 10x slower.
torch.set_num_threads(1)
