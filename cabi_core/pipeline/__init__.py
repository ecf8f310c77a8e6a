"""The cell as a pipeline of stages over the Zarr store, without Prefect: the typed cell config
(:mod:`.config`), the store layout of stage refs, slots and keys (:mod:`.layout`), committed groups
(:mod:`.store`), leases and fault injection (:mod:`.lease`, :mod:`.faults`), what each stage computes
(:mod:`.stages`, :mod:`.train_stage`) and the time estimate (:mod:`.estimate`)."""
