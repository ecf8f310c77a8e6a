"""Stage 3, training a learner on the mix: the η mix (:mod:`.mixing`), the loop for one learner or
a stack of seeds (:mod:`.loop`), its typed settings (:mod:`.settings`), seeded evaluation
(:mod:`.evaluation`) and the atomic checkpoints that make resume exact (:mod:`.checkpoint`)."""
