"""Stage 1, the learned models: dynamics ensembles (forward and backward, :mod:`.dynamics`) and the
CVAE rollout policies (:mod:`.cvae`) that imagination rolls out with."""
