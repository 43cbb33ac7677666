"""Pose jobs of the service: the SQLite job store (store), the runner thread of the server (runner)
and the process that runs one job (worker: ``python -m api.service.jobs.worker``)."""
