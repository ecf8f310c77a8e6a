"""Deployment definitions for the Prefect server (work pool, the ``cabi`` grid deployments).

The grid flow and its deployments (``full-grid``, ``smoke``, ``k-sweep``, ``eta-grid``,
``ablation``, ``riskworld``) are defined with the orchestration work; nothing here is imported by
``cabi_core``.
"""
