"""Service layer of lidartouch: the ``lidartouch`` command line and the HTTP API."""
