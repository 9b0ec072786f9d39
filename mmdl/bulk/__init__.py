"""Bulk generation: many seeds on a dask cluster, resumable, idempotent and safe beside other jobs.

Modules: ``jobs`` (:func:`~mmdl.bulk.jobs.run_job`, the driver: seed scheduling, results and
progress), ``log`` (the JSON-lines job log), ``tasks`` (the dask task that runs one stage of one
seed on a worker), ``lease`` (per-seed leases and their heartbeat) and ``cluster`` (LocalCluster
sizing, joining a scheduler, SLURM via dask-jobqueue). One seed in one process is
``mmdl.pipeline.run.generate``.
"""
