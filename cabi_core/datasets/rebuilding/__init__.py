"""Rebuilding D4RL datasets offline with D4RL's recipes (:mod:`.recipes`): the SAC run whose replay
buffer is medium-replay (:mod:`.sac`, :mod:`.medium_replay`) and ``mlp-policy/1`` behaviour
policies (:mod:`.behaviour_policies`)."""
