"""The lidartouch HTTP service (FastAPI): depth, sparse depth, poses, pose jobs, health and metrics.

``create_app(settings)`` in :mod:`api.service.app` builds an app; ``lidartouch serve`` runs it with
uvicorn; :func:`api.client.in_process.serve_in_background` runs one in a thread.
"""
