"""cabi_core: the CABI library (no Prefect in here; usable from a notebook).

CABI (Confidence-Aware Bidirectional offline model-based Imagination, Lyu et al., NeurIPS 2022)
augments an offline dataset with imagined transitions that a forward and a backward dynamics
model agree on, then trains a model-free offline learner on the mix.
"""

__version__ = "0.1.0"
