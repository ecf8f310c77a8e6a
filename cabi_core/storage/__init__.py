"""Storage: where every stage's result is kept and who may write it, below the experiment.

- :mod:`.store`: Zarr groups (named arrays plus JSON attrs) committed by one final attrs update,
  with checksums and provenance; a group is done only when that commit says so.
- :mod:`.objectstore`: ``s3://`` roots: one typed set of settings for how a bucket is reached.
- :mod:`.lease`: one computer of a stage group at a time (a lock file, or an object on s3).
- :mod:`.s3lease`: the lease on an object store, by conditional writes.
- :mod:`.leasehold`: what a holder keeps: whether its lease is still its own when it commits.
- :mod:`.faults`: deterministic kill points for the kill-anywhere tests.
"""
