"""What two or more roles share: config, the wire protocol, the bus, recording, environments,
the policy and weights formats.

Terms: a *chunk* is up to ``actor.chunk_length`` consecutive steps of one environment, never
spanning an episode end; ``(actor, seq)`` names it uniquely for a run's life (``actor`` is a slot
plus an incarnation, ``a0.1``); a *version* is the learner's weights counter, stamped on every
weight set and every chunk; *policy lag* is the learner's version minus a chunk's.
"""
