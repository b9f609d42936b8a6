"""The exact navigation program: occupancy on a Markov-chain discretisation of the PF generator.

See ``docs/markov-chain.md``.
"""
