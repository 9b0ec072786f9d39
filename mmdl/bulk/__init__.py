"""Bulk generation: many seeds on a dask cluster, resumable, idempotent and safe beside other jobs.

Modules: ``jobs`` (:func:`~mmdl.bulk.jobs.run_job`, the driver: seed scheduling, results and
progress), ``log`` (the JSON-lines job log), ``tasks`` (the dask task that runs one stage of one
seed on a worker) and ``cluster`` (LocalCluster sizing, joining a scheduler, SLURM via
dask-jobqueue). The per-seed leases are ``mmdl.pipeline.lease``, which one seed in one process
(``mmdl.pipeline.run.generate``) takes too.
"""
